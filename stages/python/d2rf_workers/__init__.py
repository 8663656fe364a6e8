"""d2rf's Python workers: pycolmap, OpenCV and onnxruntime behind one JSON protocol.

Run as ``python -m d2rf_workers <name>``. The protocol (see protocol.py) is:
one JSON request on stdin, progress and log lines on stderr, one JSON result on stdout.
"""
