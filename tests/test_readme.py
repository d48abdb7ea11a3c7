"""The README and the docs against the code: every command in their bash blocks and inline code names a real
subcommand, script or make target and only flags it accepts; every link inside the repository resolves; the README
stays a product page, and its figures table is the one `scripts/readme_figures.py` generates from the reports."""

from __future__ import annotations

import argparse
import ast
import importlib.util
import json
import re
import shlex
from pathlib import Path

import pytest

from occupancy_cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
# Every page whose commands and links are checked: the README, docs/, the clients' guide and the contributors' guide.
PAGES = [README, *sorted((ROOT / "docs").glob("*.md")), ROOT / "clients" / "README.md"] + (
    [ROOT / "CONTRIBUTING.md"] if (ROOT / "CONTRIBUTING.md").exists() else []
)
# `python -m MODULE` commands the pages document, and the file whose argparse flags they take
MODULES = {"occupancy_client": ROOT / "clients" / "python" / "src" / "occupancy_client" / "cli.py"}

_spec = importlib.util.spec_from_file_location("readme_figures", ROOT / "scripts" / "readme_figures.py")
readme_figures = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(readme_figures)


def _commands(text: str) -> list[str]:
    """The command lines of the markdown's ```bash blocks (comments dropped, `\\` continuations joined), then its
    inline code spans that start a command (a span may wrap over lines)."""
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith("#"):
                lines.append(line)
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    lines += [span.replace("\n", " ") for span in re.findall(r"`([^`]+)`", prose)]
    starts = ("occupancy ", "make ", "python ", "bash scripts/", "scripts/", "clients/examples/", "torchrun ")
    return [c for c in lines if re.sub(r"^(\S*/)?(?=occupancy |python )", "", c).startswith(starts)]


def _subcommand_flags(parser: argparse.ArgumentParser) -> dict[str, set[str]]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {opt for action in p._actions for opt in action.option_strings} for name, p in sub.choices.items()}


def _script_flags(path: Path) -> set[str]:
    """The option strings of every `add_argument` call in a script's source, plus argparse's own -h/--help."""
    flags = {"-h", "--help"}
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "add_argument":
            flags |= {a.value for a in node.args if isinstance(a, ast.Constant) and str(a.value).startswith("-")}
    return flags


def _make_targets() -> set[str]:
    return {m[1] for m in re.finditer(r"^([a-z][\w-]*):", (ROOT / "Makefile").read_text(), flags=re.M)}


def _tokens(command: str) -> list[str]:
    """The words of one command up to its first pipe or redirection; brackets of optional parts dropped."""
    command = re.split(r"\s[|>]|\s<<|\s&(\s|$)", command.replace("[", " ").replace("]", " "))[0]
    return shlex.split(command)


def _check(command: str, known: dict[str, set[str]], targets: set[str]) -> list[str]:
    """The problems of one command: an unknown subcommand, script, module or make target, or a flag it lacks."""
    tokens = _tokens(command)
    words = [re.sub(r"^\S*/(?=occupancy$|python$)", "", t) for t in tokens]
    if "occupancy_cli" in words or words[0] == "occupancy":
        start = words.index("occupancy_cli") if "occupancy_cli" in words else 0
        name, accepted = words[start + 1], known.get(words[start + 1])
        if accepted is None:
            return [f"{command!r}: no subcommand {name!r}"]
        args = words[start + 2 :]
    elif words[0] == "make":
        missing = [t for t in words[1:] if "=" not in t and t not in targets]
        return [f"{command!r}: the Makefile has no target {t!r}" for t in missing]
    else:
        if words[0] in ("python", "bash") and words[1:2] == ["-m"]:
            path = MODULES.get(words[2])
            if path is None:
                return [f"{command!r}: no documented module {words[2]!r}"]
            args = words[3:]
        else:
            script = next((t for t in words if t.endswith((".py", ".sh"))), None)
            if script is None:
                return []  # a python snippet or a heredoc, not a script
            path, args = ROOT / script, words[words.index(script) + 1 :]
            if not path.exists():
                return [f"{command!r}: no file {script}"]
            if path.suffix == ".sh":
                return []
        name, accepted = path.name, _script_flags(path)
    flags = [t.split("=")[0] for t in args if t.startswith("--")]
    return [f"{command!r}: {name} has no flag {f}" for f in flags if f not in accepted]


def _problems(commands: list[str]) -> list[str]:
    known, targets = _subcommand_flags(build_parser()), _make_targets()
    return [p for command in commands for p in _check(command, known, targets)]


def test_commands_are_read_with_their_flags_in_every_form():
    known, targets = _subcommand_flags(build_parser()), _make_targets()
    assert _check("occupancy eval --model M [--split eval] [--figures N]", known, targets) == []
    assert _check("occupancy eval --model M [--no-such-flag]", known, targets) == [
        "'occupancy eval --model M [--no-such-flag]': eval has no flag --no-such-flag"
    ]
    assert _check("torchrun --nproc_per_node=2 -m occupancy_cli train --config tiny", known, targets) == []
    assert _check(".venv/bin/occupancy serve --port 8000 &", known, targets) == []
    assert _check("occupancy openapi > openapi/openapi.json", known, targets) == []
    assert _check("occupancy nothing --x", known, targets) == ["'occupancy nothing --x': no subcommand 'nothing'"]
    assert _check("scripts/compare_models.py --models A B --bogus", known, targets) == [
        "'scripts/compare_models.py --models A B --bogus': compare_models.py has no flag --bogus"
    ]
    assert _check("python scripts/no_such_script.py", known, targets) == [
        "'python scripts/no_such_script.py': no file scripts/no_such_script.py"
    ]
    assert _check("python -m occupancy_client DIR --url U --out D", known, targets) == []
    assert _check("make serve SERVE_ARGS=x", known, targets) == []
    assert _check("make deploy", known, targets) == ["'make deploy': the Makefile has no target 'deploy'"]


def test_commands_on_every_page_use_real_subcommands_scripts_and_flags():
    counts = {}
    for page in PAGES:
        commands = _commands(page.read_text())
        counts[str(page.relative_to(ROOT))] = len(commands)
        problems = _problems(commands)
        assert not problems, f"{page}:\n" + "\n".join(problems)
    # the pages hold commands, so a change in how they are written cannot make this test vacuous
    assert counts["README.md"] >= 8 and sum(counts.values()) >= 60, counts


def _anchors(page: Path) -> set[str]:
    """GitHub's anchors of a page's headings: lower case, punctuation but - and _ dropped, spaces to hyphens."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    headings = re.findall(r"^#+ (.+)$", text, flags=re.M)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-") for h in headings}


def test_links_inside_the_repository_resolve():
    problems = []
    for page in PAGES:
        text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            file = (page.parent / path).resolve() if path else page
            if not file.is_relative_to(ROOT):
                continue  # outside the repository (the shared conventions)
            if not file.exists():
                problems.append(f"{page.name}: {target} (no file)")
            elif anchor and file.suffix == ".md" and anchor not in _anchors(file):
                problems.append(f"{page.name}: {target} (no heading #{anchor})")
    assert not problems, "\n".join(problems)


def test_readme_is_a_product_page():
    text = README.read_text()
    assert len(text.splitlines()) <= 200
    headings = re.findall(r"^#+ (.+)$", re.sub(r"```.*?```", "", text, flags=re.S), flags=re.M)
    assert headings and not [h for h in headings if re.search(r"\d", h)], headings
    process = re.compile(r"\b(session|issue|we tried|helper|stage|this time)\b", re.I)
    assert not process.findall(text), process.findall(text)


def test_readme_figures_table_is_the_generated_one():
    assert README.read_text() == readme_figures.generated_readme(), "run: python scripts/readme_figures.py"


def test_figures_table_reads_the_served_eval_and_the_bench_total():
    text = readme_figures.generated_readme()
    table = text.split(readme_figures.START)[1].split(readme_figures.END)[0]
    manifest = json.loads((readme_figures.DEFAULT_MODEL_DIR / "manifest.json").read_text())
    served = {r["setting"]: r for r in manifest["int8"]["eval"]["rows"]}
    row = next(line for line in table.splitlines() if line.startswith("| depth error (mm)"))
    assert f"| {1000 * served['left_lmr']['mae_depth_m']:.1f} / " in row
    bench = readme_figures.bench_latency()
    assert f"{bench['median_ms']:.0f} / {bench['p95_ms']:.0f}" in table
    assert manifest["version"] in table


def test_bench_parsing_names_the_file_and_the_line_it_expected(tmp_path):
    bench = tmp_path / "bench.txt"
    header = "model workspace-occupancy-cpu 0.10.0 from /m\nprecision x; threads: 2; y\nCPU: AMD EPYC (avx512_bf16)\n"
    block = "\nstandard request, fast path (3 runs):\n"
    bench.write_text(header + block + "  total       median    261.8 ms   p95    281.6 ms\n")
    assert readme_figures.bench_latency(bench) == {
        "model": ("workspace-occupancy-cpu", "0.10.0"),
        "cpu": "AMD EPYC (avx512_bf16)",
        "threads": 2,
        "matmul_gflops": None,
        "runs": 3,
        "median_ms": 261.8,
        "p95_ms": 281.6,
    }
    matmul = "matmul (2048x2048 fp32, 2 torch threads) at the start: 152 GFLOP/s\n"
    warmed = "\nstandard request, fast path (3 runs, after 20 warm-up requests):\n"
    bench.write_text(header + matmul + warmed + "  total       median    261.8 ms   p95    281.6 ms\n")
    found = readme_figures.bench_latency(bench)
    assert (found["matmul_gflops"], found["runs"], found["median_ms"]) == (152, 3, 261.8)
    bench.write_text(header + block + "  decode  median 5.7 ms   p95 5.8 ms\n\n  total    median 1 ms   p95 2 ms\n")
    with pytest.raises(readme_figures.ReportFormatError, match=r"bench\.txt: expected a line '  total .*lines 5-6"):
        readme_figures.bench_latency(bench)
    bench.write_text(header)
    with pytest.raises(readme_figures.ReportFormatError, match=r"bench\.txt: expected a line 'standard request, fast"):
        readme_figures.bench_latency(bench)
    with pytest.raises(readme_figures.ReportFormatError, match=r"missing\.txt: missing"):
        readme_figures.bench_latency(tmp_path / "missing.txt")


def test_a_bench_of_another_model_is_refused(tmp_path):
    manifest_path = readme_figures.DEFAULT_MODEL_DIR / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    bench = {**readme_figures.bench_latency(), "model": (manifest["name"], "0.0.1")}
    with pytest.raises(readme_figures.ReportFormatError, match=r"names workspace-occupancy-cpu 0\.0\.1.*rerun"):
        readme_figures.headline_table(manifest, bench, manifest_path)
