"""Every generated table of the documents and the README's headline figures, written again
from bench/results alone: the bounds (docs/bounds.md, bench.spread), the repeatability table (docs/guide.md,
bench.repeat), the campaigns' speed-up and the cost of parallel HIL runs
(docs/campaigns.md) and the planted regressions
(docs/results.md, bench.mutants), the robustness map's tables, the filter's ratio, the C
step per h, the plain predictor beside the robust mode and the 100 Hz HIL runs
(docs/results.md, bench.robustness, filter_ratio, codegen, modes_hil and hil), what a key costs and the attacks'
table (docs/protocol.md, bench.secoc and bench.attacks), the injection matrix, the
combined impairments, the fleet's scaling and the Foxglove bridge's cost (docs/operations.md). Runs
nothing.

    python -m bench.report
"""

from __future__ import annotations

import json
import sys

from bench import (
    attacks,
    campaign_hil,
    campaign_speedup,
    cia402,
    codegen,
    controller,
    filter_ratio,
    fleet,
    foxglove,
    frame_budget,
    hil,
    injection,
    khz,
    load,
    modes_hil,
    mutants,
    paper,
    repeat,
    robustness,
    secoc,
    spread,
    stalls,
)
from bench.docblock import Block
from bench.headlines import BLOCK as HEADLINES

# every generated block of the documents
BENCHES = (repeat, robustness, filter_ratio, paper, controller, codegen, campaign_speedup, campaign_hil, hil, modes_hil,
           secoc, attacks, stalls, fleet, foxglove, load, khz, cia402, mutants)
CONTROLLER_OTHERS = Block("controller_others", controller.DOC, controller.OTHERS_BEGIN, controller.OTHERS_END,
                          controller.RESULTS, controller.others_block)
CONTROLLER_ACADOS = Block("controller_acados", controller.DOC, controller.ACADOS_BEGIN, controller.ACADOS_END,
                          controller.RESULTS, controller.acados_block)
MUTANT_SELECTION = Block("mutant_selection", mutants.DOC, mutants.SELECTION_BEGIN, mutants.SELECTION_END,
                         mutants.RESULTS, mutants.selection_block)
MUTANTS_AT_THE_BOUNDS = Block("mutants_at_the_bounds", mutants.DOC, mutants.BOUNDS_BEGIN, mutants.BOUNDS_END,
                              mutants.RESULTS, mutants.at_the_bounds_block)
BLOCKS = (*(Block.of(b) for b in BENCHES), *injection.BLOCKS, *frame_budget.BLOCKS, CONTROLLER_OTHERS,
          CONTROLLER_ACADOS, MUTANT_SELECTION, MUTANTS_AT_THE_BOUNDS, HEADLINES)


def main(argv: list[str] | None = None) -> int:
    """Write each generated block from its results file; say which."""
    if argv:
        print("python -m bench.report takes no options", file=sys.stderr)
        return 2
    spread.write_results(json.loads(spread.RESULTS.read_text()), spread.RESULTS)
    print(f"{spread.BOUNDS_DOC} from {spread.RESULTS}")
    for block in BLOCKS:
        if not block.ready():
            print(f"{block.doc}: no {block.results} yet, left as it is")
            continue
        block.write()
        print(f"{block.doc}: {block.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
