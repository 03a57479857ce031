"""The one JSON summary of scripts/device_check.sh, from what each step left in its folder:
NAME.status (`ran RC T0 T1 LIMIT` or `skipped WHY`), NAME.out / NAME.err (its output),
NAME.json (a result file the step wrote) and NAME.smi (GPU memory in use, MiB, sampled).

Every step appears with `status` ok, failed (with `error`) or skipped (with `why`). The exit
status is 1 when a step failed, else 0; the summary is printed either way.
"""

import argparse
import json
import os
import time

STEPS = ["environment", "checkpoint", "decode", "ppo_update", "actor", "allreduce", "allreduce_embedded",
         "ppo_tiny"]


def tail(path, lines=15):
    try:
        with open(path, errors="replace") as f:
            return "\n".join(f.read().strip().splitlines()[-lines:])
    except OSError:
        return ""


def last_json_line(path):
    try:
        with open(path, errors="replace") as f:
            lines = [line for line in f.read().splitlines() if line.strip()]
    except OSError:
        return None
    for line in reversed(lines):
        try:
            value = json.loads(line)
        except ValueError:
            continue
        if isinstance(value, dict):
            return value
    return None


def gpu_peak_mib(path):
    try:
        with open(path) as f:
            values = [float(v) for v in f.read().split() if v.replace(".", "", 1).isdigit()]
    except OSError:
        return None
    return max(values) if values else None


def summarise(steps, name):
    base = os.path.join(steps, name)
    try:
        with open(base + ".status") as f:
            words = f.read().strip().split(" ", 1)
    except OSError:
        return {"status": "failed", "error": "the step did not run (no status file)"}
    if words[0] == "skipped":
        return {"status": "skipped", "why": words[1] if len(words) > 1 else ""}
    rc, t0, t1, limit = words[1].split()
    out = {"seconds": round(float(t1) - float(t0), 2), "timeout_s": int(limit)}
    result = None
    if os.path.exists(base + ".json"):
        try:
            with open(base + ".json") as f:
                result = json.load(f)
        except ValueError as e:
            out["error"] = f"{name}.json is not JSON: {e}"
    else:
        result = last_json_line(base + ".out")
    peak = gpu_peak_mib(base + ".smi")
    if peak is not None:
        out["gpu_memory_peak_mib"] = peak
        out["gpu_memory_note"] = "nvidia-smi memory.used every 200 ms: the whole GPU, allocator cache included"
    rc = int(rc)
    if rc in (124, 137):
        out.update(status="failed", error=f"timed out after {limit} s\n" + tail(base + ".err"))
    elif rc != 0:
        out.update(status="failed", error=f"exit status {rc}\n" + tail(base + ".err"))
    elif "error" in out:
        out["status"] = "failed"
    elif name == "allreduce" and not (result or {}).get("correct", False):
        out.update(status="failed", error="the all-reduce of known values gave a wrong sum")
    else:
        out["status"] = "ok"
        if result is None:
            out["output"] = tail(base + ".out", 3)
    if result is not None:
        out["result"] = result
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--steps", required=True)
    p.add_argument("--dry-run", type=int, default=0)
    p.add_argument("--device", required=True)
    p.add_argument("--model", required=True)
    p.add_argument("--hyper", required=True)
    p.add_argument("--budget", type=int, required=True)
    p.add_argument("--started", type=float, required=True)
    p.add_argument("--out", default="")
    a = p.parse_args()
    steps = {name: summarise(a.steps, name) for name in STEPS}
    failed = [n for n, s in steps.items() if s["status"] == "failed"]
    summary = {
        "check": "vla-rl device check",
        "dry_run": bool(a.dry_run),
        "device": a.device,
        "openvla": a.model,
        "hypervla": a.hyper,
        "budget_s": a.budget,
        "total_s": round(time.time() - a.started, 1),
        "ok": not failed,
        "failed": failed,
        "steps": steps,
    }
    text = json.dumps(summary)
    print(text)
    if a.out:
        with open(a.out, "w") as f:
            f.write(text + "\n")
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
