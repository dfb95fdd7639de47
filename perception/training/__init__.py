"""Training of the corner network on synthetic data rendered with `sim`.

`synthetic` renders samples of procedural objects, `data` caches them on disk and feeds the
trainer, `losses` holds the loss terms, `trainer` the resumable loop (`boxgrasp train`).
This is the one part of `perception` that imports `sim` and `scenes`.
"""
