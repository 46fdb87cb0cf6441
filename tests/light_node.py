"""Run the ``aerosafe`` command as the light node install has it: no pandas, pyarrow, scipy,
torch, mcap, cma, soundfile, scikit-learn or matplotlib (``python tests/light_node.py node
...``). Importing any of them raises ImportError, as it would on a Pi with only the core and
``[node]`` dependencies installed; the dependency list itself is checked in
tests/unit/test_packaging.py."""

from __future__ import annotations

import importlib.abc
import sys

HEAVY = ("pandas", "pyarrow", "scipy", "torch", "mcap", "cma", "soundfile", "sklearn",
         "matplotlib", "threadpoolctl", "onnxruntime", "rerun")


class _Absent(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in HEAVY:
            raise ImportError(f"{name} is not part of the node install", name=name)
        return None


def main() -> None:
    sys.meta_path.insert(0, _Absent())
    from aerosafe_daq.cli import main as cli

    sys.argv = ["aerosafe", *sys.argv[1:]]
    cli()


if __name__ == "__main__":
    main()
