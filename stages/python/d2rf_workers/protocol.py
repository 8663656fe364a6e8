"""The worker protocol, one place.

Request (stdin, one JSON object):
    {"params": {...}, "inputs": {"frames": "/abs/artifact/dir", ...},
     "files": {"video": "/abs/file", ...}, "out_dir": "/abs/fresh/dir"}
Progress (stderr, one JSON object per line):
    {"progress": [done, total], "message": "optional text"}
Log (stderr): any other line; the binary keeps it in the stage log and shows it on failure.
Result (stdout, one JSON object) and exit code 0 on success.
Error: {"error": "message naming the file and the problem", "file": "/path or null"}
on stdout and exit code 1 (2 for an internal bug, with the traceback on stderr).
"""
import json
import sys
import time


class WorkerError(Exception):
    """A user-facing failure: bad input, a model that does not fit, a reconstruction that failed."""

    def __init__(self, message, file=None):
        super().__init__(message)
        self.message = message
        self.file = None if file is None else str(file)


_last_progress = [0.0]


def progress(done, total, message=None, force=False):
    """Report progress; throttled to ~20 lines a second unless forced or finished."""
    now = time.monotonic()
    if not force and done < total and now - _last_progress[0] < 0.05:
        return
    _last_progress[0] = now
    line = {"progress": [int(done), int(total)]}
    if message:
        line["message"] = str(message)
    sys.stderr.write(json.dumps(line) + "\n")
    sys.stderr.flush()


def log(*parts):
    sys.stderr.write(" ".join(str(p) for p in parts) + "\n")
    sys.stderr.flush()


def read_request():
    raw = sys.stdin.read()
    try:
        req = json.loads(raw)
    except json.JSONDecodeError as e:
        raise WorkerError(f"worker request is not JSON: {e}")
    if not isinstance(req, dict):
        raise WorkerError("worker request must be a JSON object")
    req.setdefault("params", {})
    req.setdefault("inputs", {})
    req.setdefault("files", {})
    return req


def write_result(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()
