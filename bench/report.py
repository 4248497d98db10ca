"""Every generated table of the documents, written again from bench/results alone: the
bounds (docs/bounds.md, bench.spread), the repeatability table (docs/guide.md,
bench.repeat), the campaigns' speed-up and the cost of parallel HIL runs
(docs/campaigns.md) and the planted regressions
(docs/results.md, bench.mutants), the robustness map's tables and the 100 Hz HIL runs
(docs/results.md, bench.robustness and bench.hil), what a key costs and the attacks'
table (docs/protocol.md, bench.secoc and bench.attacks). Runs nothing.

    python -m bench.report
"""

from __future__ import annotations

import json
import sys

from bench import attacks, campaign_hil, campaign_speedup, hil, mutants, repeat, robustness, secoc, spread

# the benches whose results fill a block of a document, each with its DOC, RESULTS and write_doc
BLOCKS = (repeat, robustness, campaign_speedup, campaign_hil, hil, secoc, attacks, mutants)


def main(argv: list[str] | None = None) -> int:
    """Write each generated block from its results file; say which."""
    if argv:
        print("python -m bench.report takes no options", file=sys.stderr)
        return 2
    spread.write_results(json.loads(spread.RESULTS.read_text()), spread.RESULTS)
    print(f"{spread.BOUNDS_DOC} from {spread.RESULTS}")
    for bench in BLOCKS:
        if not bench.RESULTS.exists():
            print(f"{bench.DOC}: no {bench.RESULTS} yet, left as it is")
            continue
        bench.write_doc(json.loads(bench.RESULTS.read_text()))
        print(f"{bench.DOC} from {bench.RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
