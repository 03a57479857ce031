import importlib.util
import json
import os
import subprocess
import sys

_path = os.path.join(os.path.dirname(__file__), "..", "..", "scripts", "pool_evals.py")
_spec = importlib.util.spec_from_file_location("pool_evals", _path)
pool_evals = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pool_evals)


def test_the_smallest_separated_difference_is_the_first_count_that_separates():
    k, n, m = 150, 600, 600  # 25% on 600 episodes against 600 more
    gain, loss = pool_evals.smallest_separated(k, n, m)
    lo, hi = pool_evals.wilson(k, n)
    up = round((gain + k / n) * m)
    assert pool_evals.wilson(up, m)[0] > hi and pool_evals.wilson(up - 1, m)[0] <= hi
    down = round((k / n - loss) * m)
    assert pool_evals.wilson(down, m)[1] < lo and pool_evals.wilson(down + 1, m)[1] >= lo
    # More episodes detect smaller effects; none separates 0/5 from below.
    assert pool_evals.smallest_separated(k, n, 6000)[0] < gain
    assert pool_evals.smallest_separated(0, 5, 5)[1] is None


def test_a_pair_prints_its_separation_and_detectable_effect(tmp_path):
    def write(name, k, n):
        path = tmp_path / name
        path.write_text(json.dumps({"overall": {"successes": k, "episodes": n}}))
        return str(path)

    out = subprocess.run(
        [sys.executable, _path, "--arm", f"A={write('a0', 20, 200)},{write('a1', 30, 200)}",
         "--arm", f"B T=1={write('b0', 80, 200)},{write('b1', 90, 200)}", "--pair", "A,B T=1"],
        capture_output=True, text=True, check=True).stdout
    assert "**12.5% [9.6, 16.1] (50/400)**" in out, out
    assert "A vs B T=1: pooled intervals separated" in out, out
    assert "separated from A's 12.5% with 400 episodes: a gain of" in out, out


def test_the_per_task_table_pools_each_task_over_the_files(tmp_path):
    def write(name, lift, put):
        path = tmp_path / name
        tasks = {"s/lift": {"successes": lift, "episodes": 20}, "s/put": {"successes": put, "episodes": 20}}
        k = lift + put
        path.write_text(json.dumps({"tasks": tasks, "overall": {"successes": k, "episodes": 40}}))
        return str(path)

    out = subprocess.run(
        [sys.executable, _path, "--arm", f"SFT={write('s0', 2, 1)},{write('s1', 4, 3)}",
         "--arm", f"RL={write('r0', 15, 2)},{write('r1', 17, 1)}", "--pair", "SFT,RL", "--per-task"],
        capture_output=True, text=True, check=True).stdout
    rows = {line.split(" | ")[0]: line for line in out.splitlines() if line.startswith("| s/")}
    # lift: 6/40 -> 32/40, separated; put: 4/40 -> 3/40, not.
    assert rows["| s/lift"].startswith("| s/lift | 15.0% [7.1, 29.1] (6/40) | 80.0% [65.2, 89.5] (32/40) | +65.0 (separated) |"), out
    assert rows["| s/put"].endswith("| -2.5 |"), out
