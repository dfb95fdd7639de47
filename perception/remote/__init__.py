"""Estimators served from another process, over a versioned msgpack protocol (WebSocket, or
plain TCP).

`perception.remote.protocol`: the wire format and a server helper (`serve`) that import
nothing of boxgrasp (numpy, msgpack and websockets alone, Python 3.8+), so that the file can
be copied into another environment (FoundationPose's, MegaPose's); docs/remote_estimator.md
describes it. `perception.remote.client.RemoteEstimator`: the client, an Estimator
(`--estimator ws://HOST:PORT` or `tcp://HOST:PORT`). `perception.remote.served.Served`: any
boxgrasp estimator behind the protocol (`boxgrasp serve NAME`).

Nothing is imported here, so that importing the protocol imports nothing else.
"""
