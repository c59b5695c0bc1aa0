"""The torch.profiler tables the benchmarks print: time per phase (the ``record_function``
labels of the code) and the operators that took most time, per unit of work (a training step,
a rendered view)."""

from __future__ import annotations


def phase_table(events, phases: tuple[str, ...], per: int, unit: str, whole_ms: float) -> dict[str, float]:
    """Print ms per ``unit`` of each phase in ``phases`` over ``per`` units of profiled work
    (``events``: ``prof.key_averages()``; CPU time, summed over threads) and its share of
    ``whole_ms``, the wall time of a unit; returns {phase: ms per unit}. A phase may hold others
    (its share includes theirs)."""
    by_name = {e.key: e for e in events}
    print(f"\n{'phase':<22}{'ms/' + unit:>12}{'share':>8}")
    table = {}
    for p in phases:
        ms = by_name[p].cpu_time_total / 1e3 / per if p in by_name else 0.0
        table[p] = ms
        print(f"{p:<22}{ms:>12.1f}{ms / max(whole_ms, 1e-9):>8.1%}")
    print(f"{'(whole ' + unit + ', wall)':<22}{whole_ms:>12.1f}")
    return table


def top_operators(events, per: int, unit: str, top: int) -> list[dict]:
    """Print the ``top`` operators by self CPU time (forward and backward) per ``unit``."""
    ops = sorted(
        (e for e in events if e.key.startswith("aten::") or "Backward" in e.key),
        key=lambda e: e.self_cpu_time_total,
        reverse=True,
    )[:top]
    print(f"\n{'operator (self time)':<44}{'ms/' + unit:>12}{'calls/' + unit:>14}")
    rows = []
    for e in ops:
        ms = e.self_cpu_time_total / 1e3 / per
        rows.append({"op": e.key, f"ms_per_{unit}": round(ms, 2), f"calls_per_{unit}": e.count / per})
        print(f"{e.key[:43]:<44}{ms:>12.1f}{e.count / per:>14.1f}")
    return rows
