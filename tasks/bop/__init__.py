"""boxgrasp scenes as a BOP dataset and back: the export (`export_bop`), the ids that tie a
BOP file to an evaluation's episodes (`tasks.bop.ids`), and `eval-bop` on a BOP dataset."""
