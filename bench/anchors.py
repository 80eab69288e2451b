"""The centralised anchors: an exact MILP (HiGHS via highspy), PyVRP and OR-Tools routing.

Each gets the same instance as ours and hands back routes only; `bench.routing.evaluate`
scores them. Their internal objectives are built to equal ours (integer-scaled, as both VRP
solvers need integers): prize-collecting, no obligation to visit, cost = fuel value per
decimetre (or decisecond with windows, loiter included), range / endurance as a hard limit.
The optional extras `.[bench]` install them; each import is local so the rest runs without.
"""

from __future__ import annotations

import math
import time

import numpy as np

from bench.routing import Result, RoutingInstance

SCALE = 10  # integer units: decimetres, deciseconds


def _timed(res: Result, t0: float, c0: float) -> Result:
    res.wall_s = time.perf_counter() - t0
    res.cpu_s = time.process_time() - c0
    return res


# --------------------------------------------------------------------------------------- MILP
def milp(inst: RoutingInstance, time_limit_s: float = 120.0) -> Result:
    """Exact optimum (proved unless the time limit is hit: `extra['gap']` > 0 then).

    Per vehicle k: arc binaries x[k,i,j] over start_k -> targets -> home, visit binaries
    y[k,i], arrival times T[k,i] (seconds) whose precedence constraints also forbid subtours.
    Windows: a_i y <= T <= b_i + M (1 - y). Cost: fuel_value / range * length (no windows) or
    fuel_value / endurance * arrival time at home (windows, loiter included).
    """
    import highspy

    t0, c0 = time.perf_counter(), time.process_time()
    n, nv = inst.n_targets, inst.n_vehicles
    d = inst.distances()
    tau = d / inst.speed_mps
    home = n
    e = inst.endurance_s
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    h.setOptionValue("time_limit", float(time_limit_s))
    h.setOptionValue("threads", 1)
    h.setOptionValue("mip_rel_gap", 1e-6)
    inf = highspy.kHighsInf
    col = 0
    costs: list[float] = []
    lower: list[float] = []
    upper: list[float] = []
    integer: list[int] = []

    def var(cost: float, lo: float, hi: float, is_int: bool) -> int:
        nonlocal col
        costs.append(cost)
        lower.append(lo)
        upper.append(hi)
        if is_int:
            integer.append(col)
        col += 1
        return col - 1

    windows = inst.windows is not None
    per_m = inst.fuel_value / inst.range_m
    x: dict[tuple[int, int, int], int] = {}
    y: dict[tuple[int, int], int] = {}
    tt: dict[tuple[int, int], int] = {}
    th: dict[int, int] = {}
    for k in range(nv):
        s = n + 1 + k
        for i in [s, *range(n)]:
            for j in [*range(n), home]:
                if i != j:
                    # minimise: HiGHS gets the negated J
                    x[k, i, j] = var(0.0 if windows else per_m * d[i, j], 0, 1, True)
        for i in range(n):
            y[k, i] = var(-float(inst.rewards[i]), 0, 1, True)
            tt[k, i] = var(0.0, 0.0, e, False)
        th[k] = var(inst.fuel_value / e if windows else 0.0, 0.0, e, False)
    h.addVars(col, np.array(lower), np.array(upper))
    h.changeColsCost(col, np.arange(col, dtype=np.int32), np.array(costs))
    h.changeColsIntegrality(len(integer), np.array(integer, dtype=np.int32),
                            np.full(len(integer), highspy.HighsVarType.kInteger))

    def row(lo: float, hi: float, terms: list[tuple[int, float]]) -> None:
        idx = np.array([t[0] for t in terms], dtype=np.int32)
        val = np.array([t[1] for t in terms], dtype=float)
        h.addRow(lo, hi, len(terms), idx, val)

    for k in range(nv):
        s = n + 1 + k
        row(1, 1, [(x[k, s, j], 1.0) for j in [*range(n), home]])
        row(1, 1, [(x[k, i, home], 1.0) for i in [s, *range(n)]])
        for i in range(n):
            ins = [(x[k, a, i], 1.0) for a in [s, *range(n)] if a != i]
            outs = [(x[k, i, b], 1.0) for b in [*range(n), home] if b != i]
            row(0, 0, [*ins, (y[k, i], -1.0)])
            row(0, 0, [*outs, (y[k, i], -1.0)])
            # T_i >= tau_si x_si (leaving the start at t = 0); T_i = 0 unless visited
            row(0, inf, [(tt[k, i], 1.0), (x[k, s, i], -float(tau[s, i]))])
            a, b = (float(w) for w in inst.windows[i]) if inst.windows is not None else (0.0, e)
            row(-inf, 0, [(tt[k, i], 1.0), (y[k, i], -min(b, e))])
            if a > 0:
                row(0, inf, [(tt[k, i], 1.0), (y[k, i], -a)])
            for j in range(n):
                if i != j:  # T_j >= T_i + tau_ij - M_ij (1 - x_ij), M_ij = b_i + tau_ij
                    mij = min(b, e) + float(tau[i, j])
                    row(float(tau[i, j]) - mij, inf,
                        [(tt[k, j], 1.0), (tt[k, i], -1.0), (x[k, i, j], -mij)])
            mih = min(b, e) + float(tau[i, home])
            row(float(tau[i, home]) - mih, inf,
                [(th[k], 1.0), (tt[k, i], -1.0), (x[k, i, home], -mih)])
        row(0, inf, [(th[k], 1.0), (x[k, s, home], -float(tau[s, home]))])
    for i in range(n):
        row(-inf, 1, [(y[k, i], 1.0) for k in range(nv)])
    h.run()
    sol = h.getSolution().col_value
    routes: dict[int, list[int]] = {}
    for k in range(nv):
        s = n + 1 + k
        route: list[int] = []
        cur = s
        for _ in range(n + 1):
            nxt = next((j for j in [*range(n), home] if j != cur and (k, cur, j) in x
                        and sol[x[k, cur, j]] > 0.5), home)
            if nxt == home:
                break
            route.append(nxt)
            cur = nxt
        routes[k] = route
    info = h.getInfo()
    res = Result("MILP (HiGHS)", routes)
    res.extra["gap"] = float(info.mip_gap) if math.isfinite(info.mip_gap) else math.inf
    res.extra["bound"] = -float(info.mip_dual_bound)
    return _timed(res, t0, c0)


# -------------------------------------------------------------------------------------- PyVRP
def pyvrp_solve(inst: RoutingInstance, budget_s: float, seed: int = 0) -> Result:
    from pyvrp import Model
    from pyvrp.stop import MaxRuntime

    t0, c0 = time.perf_counter(), time.process_time()
    n, nv = inst.n_targets, inst.n_vehicles
    pts = inst.nodes()
    d = inst.distances()
    windows = inst.windows is not None
    # one unit of cost = 1 dm of flight (no windows) or 1 ds of flight time (windows)
    unit_value = (inst.range_m if not windows else inst.endurance_s) * SCALE / inst.fuel_value
    m = Model()
    # locations in our node order: targets, home, starts
    locs = [m.add_location(x=float(p[0]), y=float(p[1])) for p in pts]
    home = m.add_depot(locs[n], name="home")
    starts = [m.add_depot(locs[n + 1 + k]) for k in range(nv)]
    for i in range(n):
        kw: dict[str, int] = {}
        if windows:
            assert inst.windows is not None
            kw = {"tw_early": round(inst.windows[i, 0] * SCALE),
                  "tw_late": math.floor(inst.windows[i, 1] * SCALE)}
        m.add_client(locs[i], prize=round(inst.rewards[i] * unit_value), required=False,
                     name=str(i), **kw)
    # Our vehicles fly home even with nothing to do; PyVRP would price an unused vehicle at 0.
    # A required zero-distance "take-off" client at each start, due at t = 0 (so only the
    # vehicle starting there can serve it), makes every vehicle used.
    for k in range(nv):
        m.add_client(locs[n + 1 + k], required=True, tw_late=0, name=f"takeoff{k}")
    e_ds = math.floor(inst.endurance_s * SCALE)
    for k in range(nv):
        if windows:
            m.add_vehicle_type(1, start_depot=starts[k], end_depot=home, tw_early=0,
                               start_late=0, tw_late=e_ds, unit_distance_cost=0,
                               unit_duration_cost=1, name=str(k))
        else:
            m.add_vehicle_type(1, start_depot=starts[k], end_depot=home, start_late=0,
                               max_distance=math.floor(inst.range_m * SCALE), name=str(k))
    for a in range(len(pts)):
        for b in range(len(pts)):
            if a != b:
                m.add_edge(locs[a], locs[b], distance=round(d[a, b] * SCALE),
                           duration=math.ceil(d[a, b] / inst.speed_mps * SCALE))
    result = m.solve(stop=MaxRuntime(budget_s), seed=seed, display=False)
    routes: dict[int, list[int]] = {k: [] for k in range(nv)}
    data = m.data()
    for r in result.best.routes():
        k = int(data.vehicle_type(r.vehicle_type()).name)
        names = [data.client(a.idx).name for a in r if a.is_client()]
        routes[k] = [int(c) for c in names if not c.startswith("takeoff")]
    res = Result(f"PyVRP {budget_s:g} s", routes)
    return _timed(res, t0, c0)


# ----------------------------------------------------------------------------------- OR-Tools
def ortools_solve(inst: RoutingInstance, budget_s: float) -> Result:
    from ortools.constraint_solver import pywrapcp, routing_enums_pb2

    t0, c0 = time.perf_counter(), time.process_time()
    n, nv = inst.n_targets, inst.n_vehicles
    d = inst.distances()
    windows = inst.windows is not None
    unit_value = (inst.range_m if not windows else inst.endurance_s) * SCALE / inst.fuel_value
    if windows:
        mat = np.ceil(d / inst.speed_mps * SCALE).astype(np.int64)
    else:
        mat = np.rint(d * SCALE).astype(np.int64)
    manager = pywrapcp.RoutingIndexManager(n + 1 + nv, nv, [n + 1 + k for k in range(nv)],
                                           [n] * nv)
    routing = pywrapcp.RoutingModel(manager)
    table = mat.tolist()

    def transit(a: int, b: int) -> int:
        return int(table[manager.IndexToNode(a)][manager.IndexToNode(b)])

    cb = routing.RegisterTransitCallback(transit)
    routing.SetArcCostEvaluatorOfAllVehicles(cb)
    cap = math.floor((inst.endurance_s if windows else inst.range_m) * SCALE)
    routing.AddDimension(cb, cap if windows else 0, cap, True, "fuel")
    dim = routing.GetDimensionOrDie("fuel")
    if windows:
        assert inst.windows is not None
        for i in range(n):
            dim.CumulVar(manager.NodeToIndex(i)).SetRange(
                round(inst.windows[i, 0] * SCALE), math.floor(inst.windows[i, 1] * SCALE))
        dim.SetSlackCostCoefficientForAllVehicles(1)  # loiter burns fuel like cruise
    for k in range(nv):
        routing.SetVehicleUsedWhenEmpty(True, k)  # an idle vehicle still flies home
    for i in range(n):
        routing.AddDisjunction([manager.NodeToIndex(i)], round(inst.rewards[i] * unit_value))
    params = pywrapcp.DefaultRoutingSearchParameters()
    params.first_solution_strategy = routing_enums_pb2.FirstSolutionStrategy.PATH_CHEAPEST_ARC
    params.local_search_metaheuristic = (
        routing_enums_pb2.LocalSearchMetaheuristic.GUIDED_LOCAL_SEARCH)
    params.time_limit.FromMilliseconds(int(budget_s * 1000))
    sol = routing.SolveWithParameters(params)
    routes: dict[int, list[int]] = {k: [] for k in range(nv)}
    if sol is not None:
        for k in range(nv):
            idx = sol.Value(routing.NextVar(routing.Start(k)))
            while not routing.IsEnd(idx):
                routes[k].append(manager.IndexToNode(idx))
                idx = sol.Value(routing.NextVar(idx))
    res = Result(f"OR-Tools {budget_s:g} s", routes)
    res.feasible = sol is not None
    return _timed(res, t0, c0)


# ------------------------------------------------------------------------ exhaustive search
def exact_dp(inst: RoutingInstance) -> Result:
    """Exact optimum by exhaustive dynamic programming (small instances: n <= ~12).

    Per vehicle, a Held-Karp pass over (visited set, last target) keeps the earliest time
    every target of the set is served inside its window (loitering allowed; earlier is never
    worse, since cost grows with the time home and waiting is free to add). That gives the
    best value of every target subset for every vehicle; a subset-convolution over vehicles
    then picks the best disjoint assignment (3^n per vehicle). A target reached late earns
    nothing but costs time, so optimal routes only hold on-time targets: the optimum of the
    benchmark's objective.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    n, nv = inst.n_targets, inst.n_vehicles
    tau = inst.distances() / inst.speed_mps
    e = inst.endurance_s
    full = 1 << n
    opens = inst.windows[:, 0] if inst.windows is not None else np.zeros(n)
    closes = inst.windows[:, 1] if inst.windows is not None else np.full(n, np.inf)
    reward_of = np.zeros(full)
    for j in range(n):
        reward_of[np.arange(full) & (1 << j) != 0] += inst.rewards[j]
    values = np.full((nv, full), -np.inf)
    parents: list[np.ndarray] = []
    ends: list[np.ndarray] = []
    for k in range(nv):
        s = n + 1 + k
        t = np.full((full, n), np.inf)
        par = np.full((full, n), -1, dtype=np.int64)
        for j in range(n):
            a = max(tau[s, j], opens[j])
            if a <= closes[j] + 1e-6:
                t[1 << j, j] = a
        for mask in range(1, full):
            row = t[mask]
            ok = np.isfinite(row)
            if not ok.any():
                continue
            # extend every end j to every k outside the mask
            cand = row[ok][:, None] + tau[:n, :n][ok]  # (ends, n)
            js = np.flatnonzero(ok)
            best_i = np.argmin(cand, axis=0)
            arr = np.maximum(cand[best_i, np.arange(n)], opens)
            for kk in np.flatnonzero(((mask >> np.arange(n)) & 1) == 0):
                if arr[kk] <= closes[kk] + 1e-6 and arr[kk] < t[mask | 1 << kk, kk]:
                    t[mask | 1 << kk, kk] = arr[kk]
                    par[mask | 1 << kk, kk] = js[best_i[kk]]
        home_t = t + tau[:n, n][None, :]
        end = np.argmin(home_t, axis=1)
        th = home_t[np.arange(full), end]
        th[0] = tau[s, n]
        val = reward_of - inst.fuel_value * th / e
        val[th > e * (1 + 1e-9)] = -np.inf
        values[k] = val
        parents.append(par)
        ends.append(end)
    # best disjoint union over vehicles: f_k(mask) = max_sub f_{k-1}(mask - sub) + v_k(sub)
    f = values[0].copy()
    choice: list[np.ndarray] = [np.arange(full)]
    for k in range(1, nv):
        g = np.full(full, -np.inf)
        pick = np.zeros(full, dtype=np.int64)
        for mask in range(full):
            sub = mask
            while True:
                v = f[mask ^ sub] + values[k, sub]
                if v > g[mask]:
                    g[mask], pick[mask] = v, sub
                if sub == 0:
                    break
                sub = (sub - 1) & mask
        f = g
        choice.append(pick)
    mask = int(np.argmax(f))
    routes: dict[int, list[int]] = {}
    for k in range(nv - 1, -1, -1):
        sub = int(choice[k][mask]) if k > 0 else mask
        route: list[int] = []
        m, j = sub, int(ends[k][sub]) if sub else -1
        while m and j >= 0:
            route.append(j)
            pj = int(parents[k][m, j])
            m &= ~(1 << j)
            j = pj
        routes[k] = route[::-1]
        mask ^= sub
    res = Result("exhaustive DP", routes)
    return _timed(res, t0, c0)
