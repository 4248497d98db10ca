"""The embedded C step per horizon: its agreement with the Python step, its code and static
memory, and its time, from `rhc-hil codegen --horizon H` (rhc_hil.codegen.checked_build).

    python -m bench.codegen [--horizons 4,10,20] [--passes 100]

Each h is built twice, in folders of their own: for this CPU (`-march=x86-64-v3` where it
has it) and with the compiler's baseline; each build's 1000 recorded closed-loop steps are
replayed `--passes` times. Writes bench/results/codegen.json and its table in
docs/results.md.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from bench.docblock import marker, publish, write_block
from rhc_hil.argtypes import positive_count
from rhc_hil.codegen import CodegenError, checked_build
from rhc_hil.params import load_params

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).with_name("results") / "codegen.json"
DOC = ROOT / "docs" / "results.md"
BEGIN, END = marker("codegen", "python -m bench.codegen", "bench/results/codegen.json")


def _bytes(count: int) -> str:
    return f"{count:,} B".replace(",", " ")


def doc_block(results: dict) -> str:
    """A row per h and build: agreement, code, static memory and the C step's times."""
    lines = ["| h | built with | max \\|u_C - u_Py\\| | code (text) | static memory (data + bss) | "
             "C step p50 / p99 / worst |", "|---|---|---|---|---|---|"]
    for row in results["builds"]:
        replay = row["replay_check"]
        lines.append(f"| {row['horizon']} | {row['target_flags'] or 'baseline'} | {replay['max_abs_diff']:.1e} | "
                     f"{_bytes(row['code_bytes'])} | "
                     f"{_bytes(row['static_bytes'])} | {replay['step_us_p50']:.1f} / {replay['step_us_p99']:.0f} / "
                     f"{replay['step_us_max']:.0f} us |")
    steps = results["builds"][0]["replay_check"]["timed_steps"]
    return "\n".join(lines + ["", f"{steps} replayed steps per build, one build after another "
                                  f"(`python -m bench.codegen`, {results['date']})."])


def write_doc(results: dict, doc: Path = DOC) -> None:
    """Put doc_block(results) between the document's markers."""
    write_block(doc, BEGIN, END, doc_block(results))


def horizons(text: str) -> tuple[int, ...]:
    """A comma-separated list of horizons."""
    return tuple(positive_count(part) for part in text.split(","))


def main(argv: list[str] | None = None) -> int:
    """Build, check and time the step at each h; write the JSON and the table."""
    parser = argparse.ArgumentParser(prog="python -m bench.codegen", description=__doc__.split("\n\n")[0])
    parser.add_argument("--horizons", type=horizons, default=(4, 10, 20), help="h values, comma-separated")
    parser.add_argument("--passes", type=positive_count, default=100, help="replay passes per h")
    args = parser.parse_args(argv)
    params = load_params()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for h in args.horizons:
            for flags in (None, ""):  # this CPU's, the baseline
                try:
                    report = checked_build(params.replace("rhc", horizon=h), Path(tmp) / f"h{h}-{len(rows)}",
                                           passes=args.passes, target_flags=flags,
                                           progress=lambda line: print(line, flush=True))
                except CodegenError as exc:
                    print(f"python -m bench.codegen: h = {h}: {exc}", file=sys.stderr)
                    return 1
                if not report["replay_check"]["agree"]:
                    print(f"python -m bench.codegen: h = {h}: the C step disagrees with Python", file=sys.stderr)
                    return 1
                rows.append({key: value for key, value in report.items()
                             if key not in ("dir", "library", "replay", "controller")})
    results = {"date": time.strftime("%Y-%m-%d"), "builds": rows}
    publish(results, RESULTS, DOC, BEGIN, END, doc_block(results))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
