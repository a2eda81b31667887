"""The seed paper's published results, entered by hand as data, each with where it is printed.

Source: the seed paper, ``shared/reference/000_b5e0c4880ddfb49f.txt`` (beside the project
checkout), Section 4 "Experiment and Result". Our copy of the text lost the body of
Table 3 (and the symbols of Table 2), so only the values the running text of Section 4
states are entered here; the levels of Table 3 the text does not state are ``None`` and
the report prints them as "not in the text". Case 1 is contest dataset 1, Case 2 is
dataset 2 (Section 4: "a second numerical example (Case 2) ... applies a set of stricter
parameters, requiring smaller error bounds").

The paper lists the *stations* of two of its routes (Figures 10 and 12), not their order;
:func:`uavgbs.reproduce.checks.reconstruct_route` recovers the orders our route checker
accepts. The deterministic rows are the public contest solutions of PROBLEM.md ("Published
reference points"), not the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass

PAPER_FILE = "shared/reference/000_b5e0c4880ddfb49f.txt"
MATCH_M = 1.0  # the paper prints lengths to the metre: within this, a length "matches"
GUROBI_DEFAULT_GAP = 1e-4  # Gurobi's default relative MIPGap
PAPER_METHOD = ("Gurobi 10.0.1, hierarchical: first minimise the number of correction points, then, with it "
                "fixed, the total flight distance (Section 4, second paragraph)")
# Section 4, last paragraph: the paper's own wording about optimality.
PAPER_OPTIMALITY_QUOTE = ("the proposed MILP-based optimization model is able to provide close-to-optimal solutions "
                          "for different operational conditions and reliability requirements")
PAPER_RESIDUAL = ("Section 2, Constr6: a failed correction leaves min(e, cap); Section 3.3, Figure 8: for a problem "
                  "station i followed by j and k, the residual is checked against the limits at j and k")
PAPER_PROBABILITY = ("Section 3.3: the product of p over the problem stations whose single failure (all other "
                     "corrections succeeding) breaks the route; our 'paper' model")


@dataclass(frozen=True)
class PublishedResult:
    """One published (count, length) at a required success probability.

    ``stations``: the route's stations as the text lists them (unordered), when it does;
    ``breaking``: the stations whose lone failure breaks the route, per the text.
    """

    dataset: int
    p_min: float | None  # None: deterministic (no chance constraint)
    count: int | None
    length: float | None  # metres, as printed (the paper rounds to the metre)
    source: str
    quote: str
    stations: tuple[int, ...] = ()
    breaking: tuple[int, ...] = ()
    notes: str = ""
    by: str = "seed paper"


PUBLISHED: tuple[PublishedResult, ...] = (
    PublishedResult(
        1, 1.0, 9, 105873.0, "Section 4, text on Figures 11-12; Table 3 discussion",
        "Figure 11 delineates the optimal flight trajectory, achieving a success probability of 100%. The trajectory "
        "is a total of 105,873 meters and traverses nine GBSs",
        stations=(503, 506, 69, 371, 194, 286, 183, 450, 368),
        notes="Figure 12: 503 and 506 are problem VCSs, 69 a problem HCS; 371, 194, 286 HCSs; 183, 450, 368 VCSs; "
              "all three problem corrections failing together still completes the mission."),
    PublishedResult(
        1, 0.8, 9, 104946.0, "Section 4, text on Figures 9-10",
        "The entire distance of the trajectory is 104,946 meters, necessitating the incorporation of nine GBSs",
        stations=(503, 91, 294, 33, 403, 501, 233, 315, 594), breaking=(294,),
        notes="Figure 10b: the failed correction at 294 breaks the limits at 233; failures at 503 and 91 are "
              "survived (the text says '503 and 294', evidently meaning 503 and 91)."),
    PublishedResult(
        1, 0.64, 9, 104065.0, "Section 4, Table 3 discussion",
        "In Case 1, with the success probability varying from 100% to 64%, we find that when it changes gradually, "
        "CPS has no variant transformation while the trajectory length is shortened slightly from 105,873 to "
        "104,065 m",
        notes="count 9 read from 'CPS has no variant transformation' between 100% and 64%."),
    PublishedResult(1, 0.512, None, None, "Table 3 (body not in our copy of the text)", ""),
    PublishedResult(
        2, 1.0, 21, 165615.0, "Section 4, Table 3 discussion",
        "more restrictive assumptions in Case 2 impose a remarkable decrease on CPS (from 21 to 16) and trajectory "
        "distance from 165,615 to 128,740 m, when the demanded probability diminishes from a deterministically "
        "imposed value of 100% to 64%"),
    PublishedResult(2, 0.8, None, None, "Table 3 (body not in our copy of the text)", ""),
    PublishedResult(
        2, 0.64, 16, 128740.0, "Section 4, Table 3 discussion",
        "more restrictive assumptions in Case 2 impose a remarkable decrease on CPS (from 21 to 16) and trajectory "
        "distance from 165,615 to 128,740 m, when the demanded probability diminishes from a deterministically "
        "imposed value of 100% to 64%"),
    PublishedResult(2, 0.512, None, None, "Table 3 (body not in our copy of the text)", ""),
    PublishedResult(
        1, None, 8, 104861.07, "PROBLEM.md, 'Published reference points' (public contest solutions)",
        "ds1: 8 stations, 104 861.07 m: A 503 294 91 607 540 250 340 277 B",
        stations=(503, 294, 91, 607, 540, 250, 340, 277), by="contest solutions"),
    PublishedResult(
        2, None, 12, 109342.28, "PROBLEM.md, 'Published reference points' (public contest solutions)",
        "ds2: 12 stations, 109 342.28 m: A 163 114 8 309 305 123 45 160 92 93 61 292 B",
        stations=(163, 114, 8, 309, 305, 123, 45, 160, 92, 93, 61, 292), by="contest solutions"),
)

# The paper's Table 3 levels (Section 4 names 100%, 80% and 64%; 0.512 = 0.8^3 is the next attainable level).
TABLE3_LEVELS: tuple[float, ...] = (1.0, 0.8, 0.64, 0.512)


def published(dataset: int, p_min: float | None) -> PublishedResult | None:
    """The published result for ``dataset`` (1 or 2) at ``p_min`` (``None``: deterministic)."""
    for r in PUBLISHED:
        if r.dataset == dataset and (r.p_min == p_min if p_min is None or r.p_min is None
                                     else abs(r.p_min - p_min) < 1e-12):
            return r
    return None
