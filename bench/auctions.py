"""Two distributed baselines, written from their papers for this benchmark.

* `greedy_auction`: the sequential single-item auction (Koenig, Tovey, Lagoudakis et al.,
  "The power of sequential single-item auctions for agent coordination", AAAI 2006; Lagoudakis
  et al., RSS 2005). Each round the auctioneer offers every unallocated target; each vehicle
  bids its best marginal gain (cheapest insertion into its current route); the single best bid
  overall wins; rounds go on until no bid is positive.
* `cbba`: the consensus-based bundle algorithm (Choi, Brunet, How, "Consensus-Based
  Decentralized Auctions for Robust Task Allocation", IEEE T-RO 25(4), 2009). Phase 1 (bundle
  construction): each vehicle greedily appends to its bundle the task of largest marginal gain
  c_ij (best insertion into its path) that beats the winning bid it believes, y_ij. Phase 2
  (consensus): vehicles exchange winning bids y, winners z and timestamps s with their
  neighbours and apply the update / reset / leave rules of the paper's Table 1; a vehicle
  outbid on a bundle task drops it and every task it added after it. Synchronous rounds over a
  fully connected network until a round changes nothing. Insertion gains of a routing score
  are not "diminishing marginal gain" (the paper's convergence condition), and plain CBBA
  cycles on them; bids are therefore warped as in Johnson, Choi, Ponda, How (2012,
  "Allowing non-submodular score functions in distributed task allocation"): a bid never
  exceeds the bids on the tasks already in the bundle.

Both score a route with the benchmark's objective (`bench.routing.route_time`): rewards that
count minus fuel_value * flight time / endurance, routes longer than the endurance excluded.
Messages count point-to-point deliveries (a broadcast to V - 1 peers counts V - 1).
"""

from __future__ import annotations

import time

import numpy as np

from bench.routing import Result, RoutingInstance, route_time

NONE = -1


class _Scorer:
    """Route values and best insertions for one instance (exact with windows: re-simulates)."""

    def __init__(self, inst: RoutingInstance) -> None:
        self.inst = inst
        self.d = inst.distances()
        self.n = inst.n_targets
        self.per_m = inst.fuel_value / inst.range_m

    def value(self, v: int, route: list[int]) -> float:
        t, counts = route_time(self.inst, v, route)
        if t > self.inst.endurance_s:
            return -np.inf
        reward = sum(float(self.inst.rewards[i]) for i, c in zip(route, counts, strict=True)
                     if c)
        return reward - self.inst.fuel_value * t / self.inst.endurance_s

    def best_insertion(self, v: int, route: list[int], base: float, j: int) -> tuple[float, int]:
        """(marginal gain, position) of the best place for task j in vehicle v's route."""
        inst = self.inst
        if inst.windows is None:
            seq = np.array([self.n + 1 + v, *route, self.n])
            a, b = seq[:-1], seq[1:]
            extra = self.d[a, j] + self.d[j, b] - self.d[a, b]
            pos = int(np.argmin(extra))
            length = float(self.d[a, b].sum() + extra[pos])
            if length > inst.range_m:
                return -np.inf, pos
            return float(inst.rewards[j]) - self.per_m * float(extra[pos]), pos
        best = (-np.inf, 0)
        for pos in range(len(route) + 1):
            g = self.value(v, [*route[:pos], j, *route[pos:]]) - base
            if g > best[0]:
                best = (g, pos)
        return best


def greedy_auction(inst: RoutingInstance) -> Result:
    t0, c0 = time.perf_counter(), time.process_time()
    sc = _Scorer(inst)
    nv = inst.n_vehicles
    routes: list[list[int]] = [[] for _ in range(nv)]
    values = [sc.value(v, []) for v in range(nv)]
    left = set(range(inst.n_targets))
    rounds = messages = 0
    while left:
        rounds += 1
        messages += 3 * nv  # call to every vehicle, one bid each, award to every vehicle
        best: tuple[float, int, int, int] | None = None  # gain, vehicle, task, position
        for v in range(nv):
            for j in sorted(left):
                g, pos = sc.best_insertion(v, routes[v], values[v], j)
                if g > 0 and (best is None or g > best[0]):
                    best = (g, v, j, pos)
        if best is None:
            break
        _, v, j, pos = best
        routes[v].insert(pos, j)
        values[v] = sc.value(v, routes[v])
        left.discard(j)
    res = Result("greedy auction", {v: r for v, r in enumerate(routes)}, rounds=rounds,
                 messages=messages)
    res.wall_s, res.cpu_s = time.perf_counter() - t0, time.process_time() - c0
    return res


class _Agent:
    def __init__(self, i: int, n: int, nv: int) -> None:
        self.i = i
        self.bundle: list[int] = []  # in the order tasks were added
        self.path: list[int] = []  # in the order they are flown
        self.y = np.zeros(n)  # winning bids
        self.z = np.full(n, NONE)  # winners
        self.s = np.zeros(nv)  # when information from each agent was last heard


def cbba(inst: RoutingInstance, max_rounds: int = 200, bundle_limit: int | None = None) -> Result:
    t0, c0 = time.perf_counter(), time.process_time()
    sc = _Scorer(inst)
    n, nv = inst.n_targets, inst.n_vehicles
    limit = bundle_limit or n
    agents = [_Agent(i, n, nv) for i in range(nv)]
    rounds = messages = 0
    converged = False
    for rnd in range(1, max_rounds + 1):
        rounds = rnd
        for a in agents:
            _build_bundle(a, sc, limit)
        before = [(a.y.copy(), a.z.copy()) for a in agents]
        snapshot = [(a.y.copy(), a.z.copy(), a.s.copy()) for a in agents]
        for a in agents:
            for k in range(nv):
                if k != a.i:
                    _consensus(a, k, *snapshot[k], now=float(rnd))
            messages += nv - 1  # each agent's (y, z, s) to every peer
            _release_outbid(a)
        changed = any(not (np.array_equal(a.y, y) and np.array_equal(a.z, z))
                      for a, (y, z) in zip(agents, before, strict=True))
        if not changed and rnd > 1:
            converged = True
            break
    res = Result("CBBA", {a.i: list(a.path) for a in agents}, rounds=rounds, messages=messages)
    res.extra["converged"] = float(converged)
    res.wall_s, res.cpu_s = time.perf_counter() - t0, time.process_time() - c0
    return res


def _build_bundle(a: _Agent, sc: _Scorer, limit: int) -> None:
    base = sc.value(a.i, a.path)
    while len(a.bundle) < limit:
        best: tuple[float, int, int] | None = None
        for j in range(sc.n):
            if j in a.bundle:
                continue
            c, pos = sc.best_insertion(a.i, a.path, base, j)
            if a.bundle:  # bid warping: bids never rise along the bundle (see cbba docstring)
                c = min(c, min(float(a.y[b]) for b in a.bundle))
            # h_ij: the bid must beat the believed winning bid (ties to the lower index)
            beats = c > a.y[j] + 1e-9 or (abs(c - a.y[j]) <= 1e-9 and a.z[j] > a.i)
            if c > 0 and beats and (best is None or c > best[0]):
                best = (c, j, pos)
        if best is None:
            return
        c, j, pos = best
        a.bundle.append(j)
        a.path.insert(pos, j)
        a.y[j], a.z[j] = c, a.i
        base = sc.value(a.i, a.path)


def _consensus(a: _Agent, k: int, yk: np.ndarray, zk: np.ndarray, sk: np.ndarray,
               now: float) -> None:
    """Table 1 of Choi, Brunet, How (2009): receiver i = a, sender k, per task j."""
    i = a.i
    si = a.s.copy()  # compare with what i knew before this message
    for j in range(len(a.y)):
        zkj, zij = int(zk[j]), int(a.z[j])
        ykj, yij = float(yk[j]), float(a.y[j])

        def newer(m: int) -> bool:
            return bool(sk[m] > si[m])

        higher = ykj > yij + 1e-9 or (abs(ykj - yij) <= 1e-9 and zkj < zij)

        act = "leave"
        if zkj == k:
            if zij == i:
                act = "update" if higher else "leave"
            elif zij in (k, NONE):
                act = "update"
            else:
                act = "update" if newer(zij) or higher else "leave"
        elif zkj == i:
            if zij == k:
                act = "reset"
            elif zij not in (i, NONE):
                act = "reset" if newer(zij) else "leave"
        elif zkj != NONE:  # sender believes a third agent m wins
            m = zkj
            if zij == i:
                act = "update" if newer(m) and higher else "leave"
            elif zij == k:
                act = "update" if newer(m) else "reset"
            elif zij in (m, NONE):
                act = "update" if newer(m) else "leave"
            else:  # receiver believes a fourth agent nn
                nn = zij
                if (newer(m) and newer(nn)) or (newer(m) and higher):
                    act = "update"
                elif newer(nn) and si[m] > sk[m]:
                    act = "reset"
        else:  # sender believes nobody
            if zij == k:
                act = "update"
            elif zij not in (i, NONE):
                act = "update" if newer(zij) else "leave"
        if act == "update":
            a.y[j], a.z[j] = ykj, zkj
        elif act == "reset":
            a.y[j], a.z[j] = 0.0, NONE
    # timestamps: direct contact now, others the newest either side heard
    a.s = np.maximum(a.s, sk)
    a.s[k] = now


def _release_outbid(a: _Agent) -> None:
    """Drop the first bundle task another agent now wins and every task added after it."""
    for n_bar, j in enumerate(a.bundle):
        if a.z[j] != a.i:
            for later in a.bundle[n_bar + 1:]:
                if a.z[later] == a.i:
                    a.y[later], a.z[later] = 0.0, NONE
            dropped = set(a.bundle[n_bar:])
            a.bundle = a.bundle[:n_bar]
            a.path = [t for t in a.path if t not in dropped]
            return
