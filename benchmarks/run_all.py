"""Run every benchmark module ``benchmarks/bench_*.py`` and print its figures.

Each module defines ``run() -> None`` that measures a figure and its peer in the same
run and prints them side by side with their ratio. ``python benchmarks/run_all.py NAME``
runs only the modules whose name contains NAME.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path


def main(argv: list[str]) -> int:
    here = Path(__file__).resolve().parent
    wanted = argv[1:]
    modules = sorted(here.glob("bench_*.py"))
    if wanted:
        modules = [m for m in modules if any(w in m.stem for w in wanted)]
    if not modules:
        print("no benchmark matched", file=sys.stderr)
        return 1
    failed = 0
    for path in modules:
        spec = importlib.util.spec_from_file_location(path.stem, path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[path.stem] = module
        spec.loader.exec_module(module)
        print(f"\n=== {path.stem} ===", flush=True)
        start = time.perf_counter()
        try:
            module.run()
        except Exception as exc:  # report and go on: one broken benchmark hides no other
            failed += 1
            print(f"FAILED: {type(exc).__name__}: {exc}", flush=True)
        print(f"({path.stem} took {time.perf_counter() - start:.1f} s)", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
