"""Nelder–Mead search of the strategies of Problems 2 and 3 (paper Section 2.2.3).

The objective is the estimated probability of fault P(Λ) of a joint strategy
Λ (one strategy vector v2 per moving robot), measured by the continuous
simulation of :mod:`spp_service.sim.simulation`: every robot goes back and
forth between its side tables with random task ends and random delays, and
a task is a fault when the robot had to change its local direction, took
more than twice its direct time, or was abandoned (docs/design.md §4).
P(Λ) = faulty tasks / tasks, over all moving robots.

How the search is set up (docs/design.md §5):

- Parameters: the free components of every moving robot's v2 = (ν, α, β, γ,
  δ); by default α, β, γ (ν = δ = 0, as the paper leaves the waist and the
  wrist roll alone), so Problem 3 has 9 parameters. Each parameter is kept in
  [−bound, bound] (v2 is scale-free: only its direction matters). The local
  direction of each robot stays that of its start strategy.
- Common random numbers: every evaluation runs the very same batches (the
  same seeds: stream 0 of the run seed), so two strategies face the same
  tasks and delays and the objective is a deterministic function of the
  parameters — which Nelder–Mead needs.
- Batches: ``tasks`` tasks per robot are cut into continuous simulations of
  ``batch_tasks`` tasks per robot each (a batch is a simulation run, not a
  task); the cut does not depend on the number of workers, so results are
  bit-identical on one core, a pool or a Dask cluster.
- Bounded cost: at most ``max_evals`` distinct objective evaluations
  (``scipy.optimize.minimize(method="Nelder-Mead")`` with ``maxfev``, plus a
  hard stop; repeated points are served from a cache). A point without any
  fault (P = 0, the least P can be) ends the search: no other point can beat
  it on these tasks.
- The moving robots (:func:`problem_robots`): the cell's own. Problem 3 moves
  every robot of the cell (on the paper's triangle r1, r2, r3; in a cell of
  six, all six, each with every interacting peer moving, as ``spp reproduce
  cell`` runs its whole cell), Problem 2 a pair of robots that interact
  (default: the cell's first robot and its first interacting peer, r1 and r2
  on the triangle); either can be named.
- Degenerate strategies — v2 all zero, or parallel to some task's direction
  u1 so that no R-subspace exists (``PlanningError`` from the planner) — get
  the penalty :data:`PENALTY` (> any probability) instead of a crash.
- The winner (and, for comparison, the start) is re-estimated on *fresh*
  tasks (stream 1 of the run seed, never seen by the search), with the
  continuous safety audit on and a Wilson 90 % interval: the search's own
  estimate is optimistically biased, being the minimum of many noisy values.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import IO, TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy import optimize as sp_optimize

from spp_service.errors import ConfigError, PlanningError
from spp_service.offline.executor import BatchExecutor, SeededBatch, batch_seeds, run_seeded
from spp_service.offline.stats import BinomialEstimate, binomial_estimate
from spp_service.planner.strategy_table import StrategyEntry

if TYPE_CHECKING:
    from spp_service.model.cell import Cell
    from spp_service.sim.simulation import BatchResult, SimSpec

__all__ = [
    "DEFAULT_FREE",
    "PARAM_NAMES",
    "PENALTY",
    "PROBLEM_ROBOTS",
    "BatchOutcome",
    "Estimate",
    "OptimizeResult",
    "Parametrisation",
    "Progress",
    "SearchResult",
    "SimObjective",
    "batch_sizes",
    "evaluate_batch",
    "nelder_mead",
    "optimize_strategies",
    "problem_robots",
    "result_entries",
]

Array = NDArray[np.float64]

#: The moving robots of each motion problem on the paper's triangle (Section 2.2.1, Fig. 2);
#: any other cell: :func:`problem_robots`.
PROBLEM_ROBOTS: Mapping[int, tuple[str, ...]] = {2: ("r1", "r2"), 3: ("r1", "r2", "r3")}


def problem_robots(
    cell: Cell, problem: int, robots: Sequence[str] | None = None
) -> tuple[str, ...]:
    """The moving robots of ``problem`` (2 or 3) in ``cell``: ``robots`` when given, checked,
    else every robot of the cell (Problem 3) or the first robot and its first interacting
    peer (Problem 2, :func:`~spp_service.planner.problems.interacting_peers`).

    Raises:
        ConfigError: an unknown problem; a robot not in the cell or named twice; Problem 2
            without exactly two robots, or two that do not interact; Problem 3 with fewer
            than three robots.
    """
    from spp_service.planner.problems import interacting_peers

    if problem not in PROBLEM_ROBOTS:
        raise ConfigError(f"problem must be 2 or 3 (Problem 1 is the sweep), got {problem!r}")
    ids = tuple(p.id for p in cell.robots)
    peers = interacting_peers(cell)
    if robots is None:
        if problem == 3:
            chosen = ids
        else:
            first = next((r for r in ids if peers[r]), None)
            if first is None:
                raise ConfigError(f"cell {cell.name!r}: no two robots interact (Problem 2)")
            chosen = (first, peers[first][0])
    else:
        chosen = tuple(robots)
    unknown = [r for r in chosen if r not in ids]
    if unknown or len(set(chosen)) != len(chosen):
        raise ConfigError(
            f"robots {list(chosen)}: each must be a robot of cell {cell.name!r} {list(ids)}, once"
        )
    if problem == 2 and (len(chosen) != 2 or chosen[1] not in peers[chosen[0]]):
        raise ConfigError(
            f"Problem 2 moves two robots that interact (a shared table or a crossing), got "
            f"{list(chosen)}"
        )
    if problem == 3 and len(chosen) < 3:
        raise ConfigError(f"Problem 3 moves three robots or more, got {list(chosen)}")
    return chosen


#: Names of the components of v2 (docs/design.md §4): waist, shoulder, elbow, wrist pitch, roll.
PARAM_NAMES: tuple[str, ...] = ("nu", "alpha", "beta", "gamma", "delta")

#: The components searched by default (ν = δ = 0).
DEFAULT_FREE: tuple[str, ...] = ("alpha", "beta", "gamma")

#: Objective value of a degenerate strategy (no R-subspace): worse than any P(Λ) ∈ [0, 1].
PENALTY = 2.0

#: Below this norm a v2 is taken as zero (it spans no subspace).
_ZERO_V2 = 1e-9


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class Parametrisation:
    """How the search vector x maps to one v2 per moving robot.

    ``base_v2[i]`` is robot i's start strategy; the components named in
    ``free`` are taken from x (robot-major: robot 0's free components, then
    robot 1's, ...), the others stay as in ``base_v2``.

    Raises:
        ConfigError: an unknown or repeated name in ``free``, or no free
            component, or a base v2 that is not five finite numbers.
    """

    robots: tuple[str, ...]
    base_v2: tuple[tuple[float, ...], ...]
    local_directions: tuple[int, ...]
    free: tuple[str, ...] = DEFAULT_FREE

    def __post_init__(self) -> None:
        unknown = [name for name in self.free if name not in PARAM_NAMES]
        if unknown or not self.free or len(set(self.free)) != len(self.free):
            raise ConfigError(
                f"free must be distinct names among {', '.join(PARAM_NAMES)}, got {list(self.free)}"
            )
        if not (len(self.robots) == len(self.base_v2) == len(self.local_directions)):
            raise ConfigError("robots, base_v2 and local_directions must have the same length")
        for robot, v2 in zip(self.robots, self.base_v2, strict=True):
            if len(v2) != 5 or not all(math.isfinite(c) for c in v2):
                raise ConfigError(f"base_v2 of {robot} must be five finite numbers, got {v2}")

    @property
    def indices(self) -> tuple[int, ...]:
        return tuple(PARAM_NAMES.index(name) for name in self.free)

    @property
    def size(self) -> int:
        """Length of x: free components × moving robots."""
        return len(self.free) * len(self.robots)

    def x0(self) -> Array:
        """The start point: the free components of the start strategies."""
        idx = self.indices
        return np.array([v2[i] for v2 in self.base_v2 for i in idx], dtype=np.float64)

    def to_v2(self, x: Sequence[float] | Array) -> tuple[tuple[float, ...], ...]:
        """One v2 per robot from the search vector x.

        Raises:
            ConfigError: x has the wrong length.
        """
        values = np.asarray(x, dtype=np.float64).ravel()
        if values.shape[0] != self.size:
            raise ConfigError(f"x must have {self.size} components, got {values.shape[0]}")
        idx = self.indices
        out = []
        for r, base in enumerate(self.base_v2):
            v2 = list(base)
            for j, i in enumerate(idx):
                v2[i] = float(values[r * len(idx) + j])
            out.append(tuple(v2))
        return tuple(out)


# --------------------------------------------------------------------------- batches


def batch_sizes(tasks: int, batch_tasks: int, name: str = "tasks") -> list[int]:
    """Cut ``tasks`` tasks per robot into batches of at most ``batch_tasks`` (last one shorter).

    Raises:
        ConfigError: ``tasks`` (called ``name`` in the message) or
            ``batch_tasks`` below 1.
    """
    if tasks < 1:
        raise ConfigError(f"{name} must be at least 1, got {tasks}")
    if batch_tasks < 1:
        raise ConfigError(f"batch_tasks must be at least 1, got {batch_tasks}")
    full, rest = divmod(tasks, batch_tasks)
    return [batch_tasks] * full + ([rest] if rest else [])


@dataclass(frozen=True)
class BatchOutcome:
    """Faults and tasks per robot of one simulation batch (or why it was degenerate)."""

    faults: tuple[int, ...]
    tasks: tuple[int, ...]
    overlaps: int = 0
    degenerate: str | None = None


def evaluate_batch(spec: SimSpec, seed: int) -> BatchOutcome:
    """Run one simulation batch and count faulty tasks per robot (picklable for executors).

    A strategy with no R-subspace for some task (``PlanningError``) gives a
    degenerate outcome instead of raising, so that the optimiser can
    penalise it.
    """
    from spp_service.sim.simulation import run_batch

    try:
        result: BatchResult = run_batch(spec, seed)
    except PlanningError as exc:
        n = len(spec.robots)
        return BatchOutcome(faults=(0,) * n, tasks=(0,) * n, degenerate=str(exc))
    faults, tasks = [], []
    for robot in spec.robots:
        records = result.tasks_of(robot.robot_id)
        tasks.append(len(records))
        faults.append(sum(1 for t in records if not t.success))
    overlaps = result.audit.overlaps if result.audit is not None else 0
    return BatchOutcome(faults=tuple(faults), tasks=tuple(tasks), overlaps=overlaps)


@dataclass(frozen=True)
class Estimate:
    """The faults of a joint strategy on a set of batches: total and per robot."""

    robots: tuple[str, ...]
    faults: tuple[int, ...]
    tasks: tuple[int, ...]
    overlaps: int
    degenerate: str | None = None

    @property
    def total_faults(self) -> int:
        return sum(self.faults)

    @property
    def total_tasks(self) -> int:
        return sum(self.tasks)

    @property
    def value(self) -> float:
        """P(Λ) = faults / tasks over all robots, or :data:`PENALTY` when degenerate."""
        if self.degenerate is not None or self.total_tasks == 0:
            return PENALTY
        return self.total_faults / self.total_tasks

    def interval(self) -> BinomialEstimate:
        """P(Λ) with its Wilson 90 % interval (over every task of every robot)."""
        return binomial_estimate(self.total_faults, self.total_tasks, 0.9, "wilson")

    def robot_interval(self, robot: str) -> BinomialEstimate:
        """One robot's fault probability with its Wilson 90 % interval."""
        i = self.robots.index(robot)
        return binomial_estimate(self.faults[i], self.tasks[i], 0.9, "wilson")

    def to_json(self) -> dict[str, Any]:
        if self.degenerate is not None:
            return {"degenerate": self.degenerate}
        total = self.interval()
        return {
            "faults": total.faults,
            "n": total.n,
            "p": total.p,
            "ci90": list(total.ci),
            "overlaps": self.overlaps,
            "robots": {
                r: {"faults": e.faults, "n": e.n, "p": e.p, "ci90": list(e.ci)}
                for r in self.robots
                for e in [self.robot_interval(r)]
            },
        }


def _combine(robots: tuple[str, ...], outcomes: Sequence[BatchOutcome]) -> Estimate:
    for outcome in outcomes:
        if outcome.degenerate is not None:
            zeros = (0,) * len(robots)
            return Estimate(robots, zeros, zeros, 0, degenerate=outcome.degenerate)
    faults = tuple(sum(o.faults[i] for o in outcomes) for i in range(len(robots)))
    tasks = tuple(sum(o.tasks[i] for o in outcomes) for i in range(len(robots)))
    return Estimate(robots, faults, tasks, sum(o.overlaps for o in outcomes))


class SimObjective:
    """P(Λ) of a joint strategy from the continuous simulation, with common random numbers.

    Every call runs the same batches (sizes from :func:`batch_sizes`, seeds
    ``batch_seed(run_seed, i, stream)``), fanned out through ``executor``;
    only the strategies change. Results are cached by v2.
    """

    def __init__(
        self,
        executor: BatchExecutor,
        base_spec: SimSpec,
        param: Parametrisation,
        tasks: int,
        batch_tasks: int,
        run_seed: int,
        stream: int = 0,
    ) -> None:
        self._executor = executor
        self._base = base_spec
        self._param = param
        self._sizes = batch_sizes(tasks, batch_tasks)
        self._run_seed = run_seed
        self._stream = stream
        self._cache: dict[tuple[tuple[float, ...], ...], Estimate] = {}
        self.evaluations = 0

    @property
    def param(self) -> Parametrisation:
        return self._param

    def estimate_v2(self, v2s: tuple[tuple[float, ...], ...]) -> Estimate:
        """Faults of the joint strategy ``v2s`` (one v2 per robot) on this objective's batches."""
        return self.estimate_many([v2s])[0]

    def estimate_many(self, points: Sequence[tuple[tuple[float, ...], ...]]) -> list[Estimate]:
        """:meth:`estimate_v2` of every joint strategy of ``points``, the batches of all the
        new ones in one map (the executor's workers kept busy across points, no wait for
        each point's slowest batch); the same estimates as one call each."""
        keys = [tuple(tuple(float(c) for c in v2) for v2 in v2s) for v2s in points]
        robots = self._param.robots
        todo: list[tuple[tuple[float, ...], ...]] = []
        for key in keys:
            if key in self._cache or key in todo:
                continue
            zero = [r for r, v2 in zip(robots, key, strict=True) if math.hypot(*v2) < _ZERO_V2]
            if zero:
                zeros = (0,) * len(robots)
                self._cache[key] = Estimate(
                    robots, zeros, zeros, 0, degenerate=f"v2 of {zero} is zero"
                )
                continue
            todo.append(key)
        if todo:
            seeds = batch_seeds(self._run_seed, len(self._sizes), self._stream)
            batches = [
                SeededBatch(evaluate_batch, spec, seed)
                for key in todo
                for spec, seed in zip(self._specs(key), seeds, strict=True)
            ]
            outcomes = self._executor.map(run_seeded, batches)
            n = len(self._sizes)
            for i, key in enumerate(todo):
                self._cache[key] = _combine(robots, outcomes[i * n : (i + 1) * n])
                self.evaluations += 1
        return [self._cache[key] for key in keys]

    def prefetch(self, xs: Sequence[Sequence[float] | Array]) -> None:
        """Evaluate the points ``xs`` ahead (:meth:`estimate_many`); calls then find them."""
        self.estimate_many([self._param.to_v2(x) for x in xs])

    def _specs(self, key: tuple[tuple[float, ...], ...]) -> list[SimSpec]:
        """The batches' specs of the joint strategy ``key``, one per batch size."""
        from spp_service.planner.subspace import Strategy
        from spp_service.sim.simulation import RobotSpec

        robots = self._param.robots
        return [
            replace(
                self._base,
                robots=tuple(
                    RobotSpec(r, Strategy(name=f"nm-{r}", v2=v2, local_direction=s))
                    for r, v2, s in zip(robots, key, self._param.local_directions, strict=True)
                ),
                tasks_per_robot=size,
            )
            for size in self._sizes
        ]

    def __call__(self, x: Sequence[float] | Array) -> float:
        return self.estimate_v2(self._param.to_v2(x)).value


# --------------------------------------------------------------------------- search


class Progress:
    """A tqdm progress bar of the evaluations on a terminal (``stream`` defaults to stderr).

    ``enabled`` None: drawn when ``stream`` is a terminal; the command line
    passes False under ``--json`` and ``--quiet``.
    """

    def __init__(
        self, total: int, stream: IO[str] | None = None, enabled: bool | None = None
    ) -> None:
        self._total = max(1, total)
        out = sys.stderr if stream is None else stream
        self._enabled = bool(out.isatty()) if enabled is None else enabled
        self._bar: Any = None
        if self._enabled:
            from tqdm import tqdm

            tqdm.monitor_interval = 0  # no monitor thread
            self._bar = tqdm(
                total=self._total, desc="epf optimize", unit="eval", file=out, leave=False
            )

    def update(self, done: int, best: float) -> None:
        if self._bar is None:
            return
        self._bar.update(max(0, min(done, self._total) - int(self._bar.n)))
        self._bar.set_postfix_str(
            "best P=degenerate" if best >= PENALTY else f"best P={best:.3f}", refresh=True
        )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


class _BudgetSpentError(Exception):
    """Raised inside the objective to stop scipy once the evaluation budget is used."""


class _LeastFoundError(Exception):
    """Raised inside the objective to stop scipy at a point with the least possible value."""


@dataclass(frozen=True)
class SearchResult:
    """The best point seen, its value, the number of evaluations and the value history."""

    x: Array
    value: float
    evaluations: int
    history: tuple[float, ...] = field(default=())
    message: str = ""


def nelder_mead(
    fn: Callable[[Array], float],
    x0: Sequence[float] | Array,
    max_evals: int,
    step: float = 0.3,
    bound: float | None = 2.0,
    on_eval: Callable[[int, float], None] | None = None,
    least: float | None = None,
    prefetch: Callable[[Sequence[Array]], object] | None = None,
) -> SearchResult:
    """Minimise ``fn`` with scipy's Nelder–Mead, at most ``max_evals`` distinct evaluations.

    The initial simplex is x0 and x0 + ``step`` eᵢ (a step of the order of
    the strategies' components, much larger than scipy's 5 % default);
    ``bound`` clips every component to [−bound, bound] (None: unbounded).
    Points scipy asks for twice are not re-evaluated. ``on_eval(count,
    best)`` is called after each new evaluation (a progress bar). ``least``:
    the smallest value ``fn`` can take (0 for a probability); a point that
    reaches it ends the search. ``prefetch(points)``, when given, is called
    once the start is evaluated (and is not the least) with the other vertices
    of the initial simplex, which scipy evaluates next one after the other (up
    to ``max_evals`` in all), so that ``fn`` can evaluate them together
    (:meth:`SimObjective.prefetch`); ``fn`` is still called for each. Only a
    vertex at the least value leaves some of them unused.

    Raises:
        ConfigError: ``max_evals`` < 1, ``step`` <= 0, ``bound`` <= 0, or
            x0 outside the bounds.
    """
    if max_evals < 1:
        raise ConfigError(f"max_evals must be at least 1, got {max_evals}")
    if not step > 0:
        raise ConfigError(f"step must be positive, got {step}")
    start = np.asarray(x0, dtype=np.float64).ravel()
    bounds = None
    if bound is not None:
        if not bound > 0:
            raise ConfigError(f"bound must be positive, got {bound}")
        if np.any(np.abs(start) > bound):
            raise ConfigError(f"x0 must lie within ±bound = ±{bound}, got {start.tolist()}")
        bounds = [(-bound, bound)] * start.shape[0]
    simplex = np.vstack([start, start + step * np.eye(start.shape[0])])
    if bound is not None:
        # a vertex beyond the bound steps the other way instead of collapsing onto it
        over = simplex > bound
        simplex[over] -= 2 * step
    ahead: list[Array] = []
    if prefetch is not None:
        first = simplex
        if bound is not None:  # as scipy puts the vertices into the bounds
            first = np.clip(np.where(simplex > bound, 2 * bound - simplex, simplex), -bound, bound)
        ahead = list(first[1:max_evals])  # once the start is known not to be the least
    seen: dict[bytes, float] = {}
    history: list[float] = []
    best_x, best = start, math.inf

    def counted(x: Array) -> float:
        nonlocal best_x, best
        key = np.asarray(x, dtype=np.float64).tobytes()
        if key in seen:
            return seen[key]
        if len(seen) >= max_evals:
            raise _BudgetSpentError
        value = float(fn(np.array(x, dtype=np.float64)))
        seen[key] = value
        history.append(value)
        if value < best:
            best_x, best = np.array(x, dtype=np.float64), value
        if on_eval is not None:
            on_eval(len(seen), best)
        if least is not None and value <= least:
            raise _LeastFoundError
        if ahead and prefetch is not None:
            points = ahead.copy()
            ahead.clear()
            prefetch(points)
        return value

    message = ""
    try:
        result = sp_optimize.minimize(
            counted,
            start,
            method="Nelder-Mead",
            bounds=bounds,
            options={
                "maxfev": max_evals,
                "initial_simplex": simplex,
                "xatol": 1e-3,
                "fatol": 1e-9,
            },
        )
        message = str(result.message)
    except _BudgetSpentError:
        message = f"stopped after {max_evals} evaluations (max_evals)"
    except _LeastFoundError:
        message = f"stopped at a point with the least possible value {least:g}"
    return SearchResult(
        x=best_x, value=best, evaluations=len(seen), history=tuple(history), message=message
    )


# --------------------------------------------------------------------------- the whole run


@dataclass(frozen=True)
class OptimizeResult:
    """What ``spp epf optimize`` found: start and best strategies, with fresh estimates."""

    problem: int
    cell: str
    robots: tuple[str, ...]
    start_names: tuple[str, ...]
    start_v2: tuple[tuple[float, ...], ...]
    best_v2: tuple[tuple[float, ...], ...]
    local_directions: tuple[int, ...]
    free: tuple[str, ...]
    search: SearchResult
    search_start: Estimate
    search_best: Estimate
    fresh_start: Estimate
    fresh_best: Estimate
    tasks: int
    fresh_tasks: int
    batch_tasks: int
    seed: int
    wall_s: float

    @property
    def fresh_verdict(self) -> str:
        """Whether the search's best beat the start on the fresh tasks (the honest test).

        "better"/"worse" only when the Wilson 90 % intervals do not overlap;
        otherwise "indistinguishable" (or "same strategy" when nothing moved).
        """
        if self.best_v2 == self.start_v2:
            return "same strategy"
        start, best = self.fresh_start, self.fresh_best
        if start.degenerate is not None or best.degenerate is not None:
            return "degenerate"
        s_low, s_high = start.interval().ci
        b_low, b_high = best.interval().ci
        if b_high < s_low:
            return "better"
        if b_low > s_high:
            return "worse"
        return "indistinguishable"

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "wall_s": self.wall_s,
            "problem": f"p{self.problem}",
            "cell": self.cell,
            "robots": list(self.robots),
            "free": list(self.free),
            "tasks_per_robot": self.tasks,
            "fresh_tasks_per_robot": self.fresh_tasks,
            "batch_tasks": self.batch_tasks,
            "evaluations": self.search.evaluations,
            "message": self.search.message,
            "history": list(self.search.history),
            "fresh_verdict": self.fresh_verdict,
            "start": {
                "strategies": dict(zip(self.robots, self.start_names, strict=True)),
                "v2": {r: list(v) for r, v in zip(self.robots, self.start_v2, strict=True)},
                "search": self.search_start.to_json(),
                "fresh": self.fresh_start.to_json(),
            },
            "best": {
                "v2": {r: list(v) for r, v in zip(self.robots, self.best_v2, strict=True)},
                "local_direction": dict(zip(self.robots, self.local_directions, strict=True)),
                "search": self.search_best.to_json(),
                "fresh": self.fresh_best.to_json(),
            },
        }


def optimize_strategies(
    executor: BatchExecutor,
    cell: Cell,
    problem: int,
    start: Sequence[tuple[str, tuple[float, ...], int]],
    tasks: int = 60,
    max_evals: int = 20,
    fresh_tasks: int | None = None,
    batch_tasks: int = 10,
    seed: int = 1,
    free: Sequence[str] = DEFAULT_FREE,
    step: float = 0.3,
    bound: float | None = None,
    progress: Progress | None = None,
    sim_options: Mapping[str, Any] | None = None,
    search: bool = True,
    robots: Sequence[str] | None = None,
) -> OptimizeResult:
    """The Nelder–Mead search of Section 2.2.3 for Problem 2 or 3, then a fresh re-estimate.

    ``start`` gives, per moving robot (:func:`problem_robots` of ``cell``, ``problem``
    and ``robots``, in that order), a (name, v2, local_direction) start strategy.
    ``tasks`` tasks per robot per evaluation (common random numbers, stream 0 of ``seed``);
    ``fresh_tasks`` (default ``tasks``) per robot for the final estimates of
    the start and the best strategy (stream 1, audited). ``sim_options``
    are extra :class:`~spp_service.sim.simulation.SimSpec` fields (e.g.
    ``delay_max_s``). ``bound`` (default: 2, or 1.25 times the largest
    start component if that is larger) keeps every component in
    [−bound, bound]. ``search=False`` skips the search (the start is
    "best"): the estimate of hand-picked (manual) strategies.

    Raises:
        ConfigError: an unknown problem, a start list of the wrong length, bad
            counts (see :func:`batch_sizes`, :func:`nelder_mead`), or moving robots
            the cell does not have (:func:`problem_robots`).
    """
    from spp_service.planner.subspace import Strategy
    from spp_service.sim.simulation import RobotSpec, SimSpec

    moving = problem_robots(cell, problem, robots)
    if len(start) != len(moving):
        raise ConfigError(
            f"start must give one strategy per moving robot {list(moving)}, got {len(start)}"
        )
    fresh = tasks if fresh_tasks is None else fresh_tasks
    batch_sizes(tasks, batch_tasks)
    batch_sizes(fresh, batch_tasks, name="fresh_tasks")
    began = time.monotonic()
    param = Parametrisation(
        robots=moving,
        base_v2=tuple(tuple(float(c) for c in v2) for _, v2, _ in start),
        local_directions=tuple(int(s) for _, _, s in start),
        free=tuple(free),
    )
    base = SimSpec(
        cell=cell,
        robots=tuple(
            RobotSpec(r, Strategy(name=name, v2=tuple(v2), local_direction=s))
            for r, (name, v2, s) in zip(moving, start, strict=True)
        ),
        audit=False,
        **dict(sim_options or {}),
    )
    if bound is None:
        bound = max(2.0, 1.25 * float(np.max(np.abs(param.x0()))))
    objective = SimObjective(executor, base, param, tasks, batch_tasks, seed, stream=0)
    on_eval = progress.update if progress is not None else None
    if search:
        try:
            found = nelder_mead(
                objective,
                param.x0(),
                max_evals,
                step,
                bound,
                on_eval,
                least=0.0,
                prefetch=objective.prefetch,
            )
        finally:
            if progress is not None:
                progress.close()
    else:
        x0 = param.x0()
        value = objective(x0)
        found = SearchResult(x0, value, objective.evaluations, (value,), "no search (manual)")
    best_v2 = param.to_v2(found.x)
    audited = replace(base, audit=True)
    fresh_objective = SimObjective(executor, audited, param, fresh, batch_tasks, seed, stream=1)
    fresh_objective.estimate_many([param.base_v2, best_v2])  # one map for both
    return OptimizeResult(
        problem=problem,
        cell=cell.name,
        robots=moving,
        start_names=tuple(name for name, _, _ in start),
        start_v2=param.base_v2,
        best_v2=best_v2,
        local_directions=param.local_directions,
        free=param.free,
        search=found,
        search_start=objective.estimate_v2(param.base_v2),
        search_best=objective.estimate_v2(best_v2),
        fresh_start=fresh_objective.estimate_v2(param.base_v2),
        fresh_best=fresh_objective.estimate_v2(best_v2),
        tasks=tasks,
        fresh_tasks=fresh,
        batch_tasks=batch_tasks,
        seed=seed,
        wall_s=time.monotonic() - began,
    )


def result_entries(result: OptimizeResult, method: str = "nelder-mead") -> list[StrategyEntry]:
    """Strategy-table entries (docs/design.md §5), one per moving robot, task ``"*"``.

    ``p_fault``, ``ci90`` (Wilson) and ``n`` are the robot's own faults on
    the fresh tasks. With ``method="manual"`` the start strategies are
    recorded instead of the search's best.

    Raises:
        ConfigError: the estimate to record is degenerate.
    """
    if method == "manual":
        v2s, estimate = result.start_v2, result.fresh_start
    else:
        v2s, estimate = result.best_v2, result.fresh_best
    if estimate.degenerate is not None:
        raise ConfigError(f"cannot record a degenerate strategy: {estimate.degenerate}")
    entries = []
    for robot, v2, s in zip(result.robots, v2s, result.local_directions, strict=True):
        e = estimate.robot_interval(robot)
        entries.append(
            StrategyEntry.model_validate(
                {
                    "problem": f"p{result.problem}",
                    "robot": robot,
                    "task": "*",
                    "v2": list(v2),
                    "local_direction": s,
                    "p_fault": e.p,
                    "ci90": list(e.ci),
                    "ci_method": "wilson",
                    "n": e.n,
                    "method": method,
                    "seed": result.seed,
                }
            )
        )
    return entries
