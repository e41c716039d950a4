#!/usr/bin/env python
"""The detour planner with its compiled, resumable search against scipy's Dijkstra.

    python benchmarks/detour_search.py [--robots 25] [--num-envs 16] [--steps 30] [--repeats 5]

Records every call the env makes to its ``ParkedDetour`` (``aim`` and ``reset``) in a run of
robots driving straight at 0.8 m/s (as in ``env_step.py``), then replays the calls through two
fresh planners, repeats interleaved:

- ``scipy``: each search builds the sparse grid graph (cached per stopped set and clearance, as
  the planner did before) and runs ``scipy.sparse.csgraph.dijkstra`` to the cost bound;
- ``compiled``: the planner as it is (``guidance/grid_search.py``), which reads the weights off
  the cell costs and stops once the robot's cell is settled.

Checks that both give the same aim points, targets and flags at every call, then prints the
median time of the whole replay, the time of the searches alone and their ratios.
"""

from __future__ import annotations

import statistics
import time

import numpy as np
import torch
from _planner_run import drive_straight, parse_args
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from srl_mpc_tensordict.guidance.detour import ParkedDetour


class _Finished:
    """A full scipy field, in the interface of ``GridSearch``."""

    done = True

    def __init__(self, pred: np.ndarray, source: int):
        self.pred, self._source = pred, source

    def reaches(self, node: int) -> bool:
        return bool(self.pred[node] >= 0 or node == self._source)

    def finish(self) -> np.ndarray:
        return self.pred


class ScipyDetour(ParkedDetour):
    """``ParkedDetour`` with scipy's Dijkstra on a sparse matrix per stopped set (the baseline)."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self._rows = np.repeat(np.arange(self.size * self.size), np.diff(self._grid.indptr))

    def _search(self, bi, known, thr, g_node, limit):
        self.searches += 1
        key = (bi, "graph", known, round(thr, 6))
        cost = self._costs(bi, known, thr)
        entry = self._fields[key]
        if len(entry) == 2:  # build the graph once per set and clearance, dropped with the costs
            g, m = self._grid, self.size * self.size
            w = g.half_len * (cost[self._rows] + cost[g.indices])  # each CSR entry's weight
            entry = self._fields[key] = (*entry, csr_matrix((w, g.indices, g.indptr), shape=(m, m)))
        _, pred = dijkstra(entry[2], indices=g_node, return_predecessors=True,
                           limit=limit * (1 + 1e-9) + 1e-9)
        return _Finished(pred, g_node)


def record(n: int, b: int, steps: int) -> tuple[dict, list]:
    """The planner's constructor keywords and its calls [(name, args, kwargs)] in an env run."""
    calls, made = [], {}
    aim, reset, init = ParkedDetour.aim, ParkedDetour.reset, ParkedDetour.__init__

    def spy_init(self, *a, **k):
        made.setdefault("args", (a, k))
        init(self, *a, **k)

    def keep(x):  # the env may write its arrays in place; shapely obstacles stay as they are
        return np.array(x) if isinstance(x, np.ndarray) else x

    def spy_aim(self, *a, **k):
        calls.append(("aim", tuple(keep(x) for x in a), {n: keep(x) for n, x in k.items()}))
        return aim(self, *a, **k)

    def spy_reset(self, worlds=None):
        if hasattr(self, "_clears"):  # not the constructor's own reset
            calls.append(("reset", (None if worlds is None else list(worlds),), {}))
        return reset(self, worlds)

    ParkedDetour.aim, ParkedDetour.reset, ParkedDetour.__init__ = spy_aim, spy_reset, spy_init
    try:
        drive_straight(n, b, steps)
    finally:
        ParkedDetour.aim, ParkedDetour.reset, ParkedDetour.__init__ = aim, reset, init
    return made["args"], calls


def replay(cls, made, calls, searches: list) -> tuple[float, list]:
    """Seconds for the whole replay on a fresh ``cls`` planner, and its outputs; appends the
    seconds spent in ``_search`` and in settling searches to ``searches``."""
    planner = cls(*made[0], **made[1])
    spent = [0.0]
    timed = planner._search

    def search(*a):
        t = time.perf_counter()
        out = timed(*a)
        spent[0] += time.perf_counter() - t
        return _Timed(out, spent)

    planner._search = search
    outs = []
    t0 = time.perf_counter()
    for name, a, k in calls:
        out = getattr(planner, name)(*a, **k)
        if name == "aim":
            outs.append(out)
    total = time.perf_counter() - t0
    searches.append(spent[0])
    return total, outs


class _Timed:
    """A search whose ``reaches``/``settle``/``finish`` calls add their time to ``spent``."""

    def __init__(self, inner, spent):
        self._inner, self._spent = inner, spent

    @property
    def pred(self):
        return self._inner.pred

    @property
    def done(self):
        return self._inner.done

    def _timed(self, name, *a):
        t = time.perf_counter()
        try:
            return getattr(self._inner, name)(*a)
        finally:
            self._spent[0] += time.perf_counter() - t

    def reaches(self, node):
        return self._timed("reaches", node)

    def finish(self):
        return self._timed("finish")


def main():
    args = parse_args(__doc__, repeats=5)
    torch.set_num_threads(1)
    made, calls = record(args.robots, args.num_envs, args.steps)
    variants = {"scipy": ScipyDetour, "compiled": ParkedDetour}
    replay(ParkedDetour, made, calls[:50], [])  # compile (or load the cached machine code)
    totals = {k: [] for k in variants}
    searches = {k: [] for k in variants}
    outs = {}
    for _ in range(args.repeats):
        for name, cls in variants.items():
            total, outs[name] = replay(cls, made, calls, searches[name])
            totals[name].append(total * 1e3)
    for a, b in zip(outs["scipy"], outs["compiled"]):
        if not all(np.array_equal(x, y) for x, y in zip(a, b)):
            raise SystemExit("the two planners disagree")
    n_aim = sum(name == "aim" for name, _, _ in calls)
    print(f"{n_aim} aim calls of N = {args.robots} × {args.num_envs} worlds, {args.steps} steps; "
          f"same aim points, targets and flags; median of {args.repeats}\n")
    print("| planner | whole replay [ms] | searches [ms] |")
    print("| --- | --- | --- |")
    med = {k: (statistics.median(totals[k]), statistics.median(searches[k]) * 1e3)
           for k in variants}
    for k in variants:
        print(f"| {k} | {med[k][0]:.0f} | {med[k][1]:.0f} |")
    print(f"| speed-up | {med['scipy'][0] / med['compiled'][0]:.2f} | "
          f"{med['scipy'][1] / med['compiled'][1]:.2f} |")


if __name__ == "__main__":
    main()
