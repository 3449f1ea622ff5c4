"""What the PyTorch references of `cargo xtask bench vs-torch` share: the timing rule and the
parity rule, so that every row is measured and checked the same way."""

import statistics
import sys
import time


def median_time(reps: int, run) -> float:
    """The median wall time of `reps` calls of `run`, after one warm-up call (as the Rust benches)."""
    run()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def check_close(where, outputs, tolerance: float) -> dict:
    """`outputs`: (name, ours, oflow's) tensors. Exits naming `where` and the output when the largest
    difference exceeds `tolerance` of oflow's largest value; returns each relative difference."""
    report = {}
    for name, ours, theirs in outputs:
        if ours.shape != theirs.shape:
            sys.exit(f"{where}: the {name} output has shape {tuple(ours.shape)}, oflow's {tuple(theirs.shape)}")
        err = (ours - theirs).abs().max().item() / max(theirs.abs().max().item(), 1e-12)
        report[name] = err
        if not err <= tolerance:
            sys.exit(f"{where}: the {name} output differs from oflow's by {err:.3g} of its largest value (tolerance {tolerance:g})")
    return report
