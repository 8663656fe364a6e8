"""Entry point: ``python -m d2rf_workers <name>`` runs ``d2rf_workers.<name>.run(request)``."""
import importlib
import os
import sys
import traceback

from .protocol import WorkerError, read_request, write_result

# Each worker is a module exposing run(request) -> dict. Keep this list in step with the files.
WORKERS = {"env", "frames", "sfm", "depth", "flow", "masks", "metrics", "bench_priors", "synth_photos"}


def main(argv):
    if len(argv) != 2 or argv[1] not in WORKERS:
        write_result({"error": f"usage: python -m d2rf_workers <{'|'.join(sorted(WORKERS))}>"})
        return 2
    try:
        module = importlib.import_module(f"d2rf_workers.{argv[1]}")
        result = module.run(read_request())
    except WorkerError as e:
        write_result({"error": e.message, "file": e.file})
        return 1
    except OSError as e:  # a file that could not be read or written: name it and the OS's reason
        traceback.print_exc(file=sys.stderr)
        reason = os.strerror(e.errno) if e.errno else str(e)
        where = f"{e.filename}: " if e.filename else ""
        write_result({"error": f"worker '{argv[1]}': {where}{reason}", "file": e.filename})
        return 1
    except Exception as e:  # a bug in the worker, not the user's fault: keep the traceback
        traceback.print_exc(file=sys.stderr)
        write_result({"error": f"internal error in worker '{argv[1]}': {type(e).__name__}: {e}"})
        return 2
    write_result(result if result is not None else {})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
