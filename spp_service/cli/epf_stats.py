"""``spp epf nmin`` and ``spp epf optimize``: EPF statistics and the strategy search.

- ``nmin`` prints eq. 11 (DESIGN.md §10: ``{"n_min", "n_min_ceil"}``).
- ``optimize`` runs the Nelder–Mead search of Section 2.2.3 for Problem 2 or 3
  and writes (or updates) a strategy table (DESIGN.md §5).
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from spp_service.cli.common import add_report_flags, fail, print_json
from spp_service.errors import SppError
from spp_service.offline.stats import n_min


def register(subparsers: Any) -> None:
    """Add ``nmin`` and ``optimize`` to the ``spp epf`` group."""
    nmin = subparsers.add_parser(
        "nmin",
        help="minimum number of trials to tell two fault probabilities apart (eq. 11)",
        description=(
            "Eq. 11 of the paper as printed, with one-sided quantiles z_{1-alpha}, z_{1-beta}. "
            "With the paper's p0=0.5, pa=0.45, alpha=beta=0.3 it gives 109.4, not the "
            "paper's 157 (which matches alpha=beta~0.265); the sweeps keep N=157 by default."
        ),
    )
    nmin.add_argument("--p0", type=float, required=True, help="fault probability under H0")
    nmin.add_argument("--pa", type=float, required=True, help="fault probability under Ha")
    nmin.add_argument("--alpha", type=float, required=True, help="type I error, in (0, 1)")
    nmin.add_argument("--beta", type=float, required=True, help="type II error, in (0, 1)")
    add_report_flags(nmin)
    nmin.set_defaults(func=_nmin)


def _nmin(args: argparse.Namespace) -> int:
    try:
        value = n_min(args.p0, args.pa, args.alpha, args.beta)
    except SppError as exc:
        return fail(str(exc))
    ceil = math.ceil(value - 1e-9)
    if args.json:
        print_json({"n_min": value, "n_min_ceil": ceil})
    else:
        print(
            f"N_min = {value:.1f} (eq. 11; at least {ceil} trials) for p0={args.p0:g}, "
            f"pa={args.pa:g}, alpha={args.alpha:g}, beta={args.beta:g}"
        )
    return 0
