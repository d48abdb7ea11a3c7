"""The README's headline figures, generated from the current reports.

Reads the shipped model's evaluation from its manifest (the rows `occupancy export --eval/--int8-eval` wrote: the
graphs as served where the folder has an int8 U-Net, with the StereoSGBM rows of the same evaluation) and its
latency from `reports/bench.txt` (`occupancy bench`), and writes one markdown table between the README's
`<!-- figures:start -->` and `<!-- figures:end -->` markers.

    python scripts/readme_figures.py            # rewrite README.md's table
    python scripts/readme_figures.py --check    # exit 1 when README.md's table is not the generated one
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from occupancy.evaluate import SETTING_LABELS
from occupancy.model_files import DEFAULT_MODEL_DIR, SGBM_PREDICTOR

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BENCH = ROOT / "reports" / "bench.txt"
START, END = "<!-- figures:start -->", "<!-- figures:end -->"
SETTINGS = ("left_mid", "stereo_mid", "left_lmr")  # the table's columns
BENCH_SETTING = "left_lmr"  # the source views of the bench's standard request
FAST_BLOCK = re.compile(r"^standard request, fast path \((\d+) runs(?:, after \d+ warm-up requests)?\):$")
STAGE_LINE = re.compile(r"^\s+(\S+)\s+median\s+([\d.]+) ms\s+p95\s+([\d.]+) ms\s*$")
MODEL_LINE = re.compile(r"^model (\S+) (\S+) from ")
MATMUL_START = re.compile(r"^matmul \(2048x2048 fp32.*\) at the start: (\d+) GFLOP/s$")


class ReportFormatError(ValueError):
    """A report that does not hold what the table needs; the message names the file and the line expected."""


def bench_latency(path: Path = BENCH) -> dict:
    """The bench's model, CPU, threads, the host's matmul rate and its fast-path total: {"model": (name, version),
    "cpu": str, "threads": int | None, "matmul_gflops": int | None, "runs": int, "median_ms": float,
    "p95_ms": float}."""
    try:
        lines = path.read_text().splitlines()
    except FileNotFoundError:
        raise ReportFormatError(f"{path}: missing (written by `occupancy bench`)") from None
    found = {}
    for line in lines:
        if (m := MODEL_LINE.match(line)) and "model" not in found:
            found["model"] = (m[1], m[2])
        elif line.startswith("CPU: ") and "cpu" not in found:
            found["cpu"] = line.removeprefix("CPU: ").strip()
        elif (m := re.search(r"\bthreads: (\d+)", line)) and "threads" not in found:
            found["threads"] = int(m[1])
        elif m := MATMUL_START.match(line):
            found["matmul_gflops"] = int(m[1])
    for key, expected in (("model", "model NAME VERSION from DIR"), ("cpu", "CPU: ...")):
        if key not in found:
            raise ReportFormatError(f"{path}: expected a line '{expected}'")
    start = next((i for i, line in enumerate(lines) if FAST_BLOCK.match(line)), None)
    if start is None:
        raise ReportFormatError(f"{path}: expected a line 'standard request, fast path (N runs):'")
    end = next((i for i in range(start + 1, len(lines)) if not lines[i].strip()), len(lines))
    for line in lines[start + 1 : end]:
        if (m := STAGE_LINE.match(line)) and m[1] == "total":
            runs = int(FAST_BLOCK.match(lines[start])[1])
            return {
                "threads": None,
                "matmul_gflops": None,
                **found,
                "runs": runs,
                "median_ms": float(m[2]),
                "p95_ms": float(m[3]),
            }
    raise ReportFormatError(
        f"{path}: expected a line '  total  median X ms   p95 Y ms' in the block 'standard request, fast path' "
        f"(lines {start + 1}-{end})"
    )


def _rows(manifest: dict, path: Path) -> tuple[list[dict], str]:
    """The model rows as served (int8 U-Net where the folder has one) and how they were served."""
    int8 = ((manifest.get("int8") or {}).get("eval") or {}).get("rows")
    if int8:
        return int8, "int8 U-Net, as `occupancy serve` serves it by default"
    rows = [r for r in (manifest.get("eval") or {}).get("rows", []) if r.get("predictor") == "model"]
    if not rows:
        raise ReportFormatError(
            f"{path}: expected evaluation rows under 'eval.rows' (written by `occupancy export --eval`)"
        )
    return rows, "fp32 graphs"


def _by_setting(rows: list[dict], predictor: str, path: Path) -> dict[str, dict]:
    found = {r["setting"]: r for r in rows if r.get("predictor") == predictor}
    missing = [s for s in SETTINGS if s not in found]
    if missing:
        raise ReportFormatError(f"{path}: expected a '{predictor}' row for setting(s) {', '.join(missing)}")
    return found


def headline_table(manifest: dict, bench: dict, manifest_path: Path, bench_path: Path = BENCH) -> str:
    """The markdown table (with its caption) of the shipped model against StereoSGBM, and the bench's latency."""
    name, version = manifest["name"], manifest["version"]
    if bench["model"] != (name, version):
        raise ReportFormatError(
            f"{bench_path}: the line 'model NAME VERSION from DIR' names {' '.join(bench['model'])}, but the shipped "
            f"model is {name} {version} ({manifest_path}): rerun `occupancy bench`"
        )
    model_rows, served = _rows(manifest, manifest_path)
    model = _by_setting(model_rows, "model", manifest_path)
    sgbm = _by_setting((manifest.get("eval") or {}).get("rows", []), SGBM_PREDICTOR, manifest_path)
    scenes = model[SETTINGS[0]]["scenes"]

    def cells(key: str, fmt) -> list[str]:
        return [f"{fmt(model[s][key])} / {fmt(sgbm[s][key])}" for s in SETTINGS]

    mm = lambda v: f"{1000 * v:.1f}"  # noqa: E731
    share = lambda v: f"{100 * v:.1f} %"  # noqa: E731
    ratio = lambda v: f"{v:.3f}"  # noqa: E731
    latency = f"{bench['median_ms']:.0f} / {bench['p95_ms']:.0f}"
    rows = [
        ("depth error (mm)", cells("mae_depth_m", mm)),
        ("depth error on surfaces no source view sees (mm)", cells("mae_occluded_m", mm)),
        ("occupancy IoU, 1 cm grid", cells("iou", ratio)),
        ("hidden surface voxels recovered", cells("occluded_voxel_recall", share)),
        ("free-space false positives", cells("free_space_fp", share)),
        ("Chamfer distance (mm)", cells("chamfer_m", mm)),
        ("latency, median / p95 (ms)", [latency if s == BENCH_SETTING else "-" for s in SETTINGS]),
    ]
    threads = f", {bench['threads']} threads" if bench["threads"] else ""
    if bench["matmul_gflops"]:
        threads += f" (a 2048x2048 fp32 matrix product at {bench['matmul_gflops']} GFLOP/s as the run began)"
    lines = [
        f"Model / SGBM: {name} {version} ({served}) against OpenCV StereoSGBM on the eye pair, on {scenes} "
        f"simulated eval scenes. Latency: one request (3 views, the 1 cm workspace grid, one depth map, 10k query "
        f"points), {bench['runs']} runs of `occupancy bench`, CPU {bench['cpu']}{threads}.",
        "",
        "| | " + " | ".join(SETTING_LABELS[s] for s in SETTINGS) + " |",
        "|---|" + "---|" * len(SETTINGS),
        *(f"| {label} | " + " | ".join(values) + " |" for label, values in rows),
    ]
    return "\n".join(lines)


def with_table(readme: str, table: str, path: Path = README) -> str:
    """`readme` with everything between the markers replaced by `table`."""
    if readme.count(START) != 1 or readme.count(END) != 1 or readme.index(START) > readme.index(END):
        raise ReportFormatError(f"{path}: expected one line '{START}' and, after it, one line '{END}'")
    head, rest = readme.split(START)
    _, tail = rest.split(END)
    return f"{head}{START}\n{table}\n{END}{tail}"


def generated_readme(readme_path: Path = README, model_dir: Path = DEFAULT_MODEL_DIR, bench_path: Path = BENCH) -> str:
    manifest_path = Path(model_dir) / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    table = headline_table(manifest, bench_latency(bench_path), manifest_path, bench_path)
    return with_table(readme_path.read_text(), table, readme_path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 when README.md's table differs, write nothing")
    args = ap.parse_args()
    try:
        text = generated_readme()
    except ReportFormatError as e:
        print(e, file=sys.stderr)
        return 2
    if args.check:
        if text != README.read_text():
            print(f"{README}: the figures table is stale; run python scripts/readme_figures.py", file=sys.stderr)
            return 1
        return 0
    README.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
