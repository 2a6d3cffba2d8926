"""Run every benchmark module in turn: ``python -m benchmarks``."""

from __future__ import annotations

import importlib
import pkgutil

import benchmarks


def main() -> None:
    for info in sorted(pkgutil.iter_modules(benchmarks.__path__), key=lambda m: m.name):
        if info.name.startswith("_"):
            continue
        print(f"== benchmarks.{info.name}")
        importlib.import_module(f"benchmarks.{info.name}").main()


if __name__ == "__main__":
    main()
