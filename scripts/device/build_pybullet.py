"""Build the pybullet module from the pack of scripts/device/pack.sh: compile its Python binding against this
interpreter and its numpy, and link it with the object files compiled where the pack was made.

Usage (from the unpacked pack's pybullet/ folder): python3 build_pybullet.py --out SITE_DIR
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy
from setuptools import Distribution, Extension
from setuptools.command.build_ext import build_ext


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="folder that receives pybullet.<abi>.so")
    args = ap.parse_args()
    spec = json.loads(Path("ext.json").read_text())
    binding, *others = spec["sources"]
    objects = [str(Path("obj") / Path(s).with_suffix(".o")) for s in others]
    missing = [o for o in objects if not Path(o).is_file()]
    if missing:
        raise SystemExit(f"build_pybullet: {len(missing)} object files missing from the pack, e.g. {missing[0]}")
    ext = Extension(
        "pybullet",
        sources=[binding],
        include_dirs=[*spec["include_dirs"], numpy.get_include()],
        extra_compile_args=spec["extra_compile_args"],
        libraries=spec["libraries"],
        extra_objects=objects,
        language="c++",  # the objects are C++: link with the C++ driver (libstdc++)
    )
    cmd = build_ext(Distribution({"name": "pybullet", "ext_modules": [ext]}))
    cmd.build_lib = args.out
    cmd.build_temp = tempfile.mkdtemp()
    cmd.ensure_finalized()
    cmd.run()


if __name__ == "__main__":
    main()
