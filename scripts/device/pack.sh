#!/usr/bin/env bash
# Packs into .device/ (git-ignored) what scripts/device/paper_run.sh needs on the GPU machine, whose Python (3.12)
# has torch, numpy, opencv, numba, scipy and tqdm but no pybullet (PyPI has no 3.12 wheel of it, and its sdist and
# its debug-built module are over the 64 MiB that travel) and no trimesh:
#   pybullet/       this venv's pybullet version built here, every object file but the Python binding's
#                   (stripped), plus that binding's source and headers and its build flags (ext.json):
#                   scripts/device/build_pybullet.py compiles the binding there against its own Python and numpy
#   pybullet_data/  the meshes occupancy.sim loads
#   *.whl           trimesh
#   expected.sha256 hashes of scene_0000 of `occupancy simulate --seed 0`, made here, to check the build there
# About 6 minutes on 2 cores (the pybullet build; a second run reuses it), 7 MB. Usage: bash scripts/device/pack.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
py=$PWD/.venv/bin/python
out=$PWD/.device
version=$($py -c "import importlib.metadata as m; print(m.version('pybullet'))")
work=$PWD/build/device-pack  # kept: a second run reuses the compiled objects
mkdir -p "$work"
rm -rf "$out" "$work/sim" && mkdir -p "$out/pybullet/obj"

src=$work/pybullet-$version
if [ ! -d "$src" ]; then
  $py -m pip download -q --no-deps --no-binary=:all: -d "$work" "pybullet==$version"
  tar xzf "$work/pybullet-$version.tar.gz" -C "$work"
fi
# the sdist's own setup.py, run only to read its extension's sources and flags
(cd "$src" && $py - "$out/pybullet/ext.json" <<'EOF'
import json, sys
import distutils.core
captured = {}
distutils.core.setup = lambda **kw: captured.update(kw)
exec(compile(open("setup.py").read(), "setup.py", "exec"), {"__name__": "__main__", "__file__": "setup.py"})
ext = next(e for e in captured["ext_modules"] if e.name == "pybullet")
spec = {"sources": ext.sources, "include_dirs": [d for d in ext.include_dirs if not d.startswith("/")],
        "extra_compile_args": ext.extra_compile_args, "libraries": ext.libraries}
json.dump(spec, open(sys.argv[1], "w"), indent=1)
EOF
) > "$work/setup_read.log"
(cd "$src" && $py setup.py build_ext > "$work/build.log" 2>&1) || { tail -50 "$work/build.log"; exit 1; }
binding=examples/pybullet/pybullet.c
(cd "$src/build/temp.linux-x86_64-cpython-$($py -c 'import sys; print("%d%d" % sys.version_info[:2])')" && find . -name '*.o' ! -path "./${binding%.c}.o" -print0 | xargs -0 strip --strip-debug &&
  find . -name '*.o' ! -path "./${binding%.c}.o" | tar cf - -T - | tar xf - -C "$out/pybullet/obj")
# the binding's source and the headers it includes from the source tree
flags=$($py -c "import json; e = json.load(open('$out/pybullet/ext.json')); print(' '.join(['-I' + d for d in e['include_dirs']] + e['extra_compile_args']))")
numpy_inc=$($py -c "import numpy; print(numpy.get_include())")
python_inc=$($py -c "import sysconfig; print(sysconfig.get_paths()['include'])")
(cd "$src" && gcc -MM $flags -I"$numpy_inc" -I"$python_inc" "$binding" |
  tr ' \\' '\n\n' | grep -v '^$' | grep -v ':$' | grep -v '^/' | xargs realpath --relative-to=. | sort -u |
  tar cf - -T - | tar xf - -C "$out/pybullet")

# pybullet_data: its __init__ and the meshes of occupancy.sim.objects.MESH_ASSETS
data=$($py -c "import pybullet_data; print(pybullet_data.getDataPath())")
$py - "$data" "$out/pybullet_data" <<'EOF'
import os, shutil, sys
from occupancy.sim.objects import MESH_ASSETS, NUM_BLOBS
data, out = sys.argv[1:]
files = ["__init__.py"] + [f for f, _ in MESH_ASSETS.values() if "{" not in f]
files += [MESH_ASSETS["blob"][0].format(index=i) for i in range(NUM_BLOBS)]
for f in list(files[1:]):  # the material files the meshes name, where pybullet_data has them
    for line in open(os.path.join(data, f), errors="replace"):
        if line.startswith("mtllib "):
            mtl = os.path.join(os.path.dirname(f), line.split(None, 1)[1].strip())
            if os.path.isfile(os.path.join(data, mtl)):
                files.append(mtl)
for f in files:
    os.makedirs(os.path.dirname(os.path.join(out, f)), exist_ok=True)
    shutil.copyfile(os.path.join(data, f), os.path.join(out, f))
EOF
$py -m pip download -q --no-deps --only-binary=:all: -d "$out" "trimesh==$($py -c "import importlib.metadata as m; print(m.version('trimesh'))")"

# hashes of the first scene of seed 0, made here with the venv's pybullet
.venv/bin/occupancy simulate --out "$work/sim" --scenes 1 --seed 0 --workers 1 > "$work/sim.log" 2>&1 ||
  { tail -20 "$work/sim.log"; exit 1; }
(cd "$work/sim/scene_0000" && find . -type f | sort | xargs sha256sum) > "$out/expected.sha256"
tar cJf "$out/pybullet_data.tar.xz" -C "$out" pybullet_data && rm -r "$out/pybullet_data"
tar cJf "$out/pybullet.tar.xz" -C "$out" pybullet && rm -r "$out/pybullet"
du -sh "$out"/*
