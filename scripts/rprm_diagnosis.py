"""What the RPRM's dense reward gives a policy's episodes, by how they fail, and what group
advantages make of it.

Inputs: a `vla-rl rprm eval --data DIR --out STEM` report (STEM.json: every episode's predicted
progress φ per step) and `envs/scripts/failure_modes.py DIR --json F` (every episode's class),
both on the same saved episodes (`vla-rl eval --save-episodes DIR`). Prints markdown tables and
writes a figure:

    .venv/bin/python scripts/rprm_diagnosis.py --report STEM.json --modes F --out FIG.png [--coef 0.5]

The figure needs matplotlib (`.venv/bin/pip install matplotlib -c requirements.txt`).

1. Per class: φ at the first and last step, its maximum, how it follows time within an episode
   (Spearman's ρ of φ vs t: a progress meter stays flat where nothing happens, a clock rises
   anyway), and the shaping an episode collects under `reward.kind = "rprm_potential"` with
   group advantages (γ = 1): λ (φ(s_T) − φ(s_0)) for a truncated failure, −λ φ(s_0) for a
   success (φ of a terminal state is 0).
2. Group advantages on episodes drawn from these (groups of --group-size, each a success with
   probability p): the share of the update's advantage mass |A| that groups without a success
   carry, for the sparse reward and for the dense ones (`rprm_potential`; `rprm_peak`, which
   pays λ (max φ − φ(s_0))), with A divided by the group's std
   (GRPO, `ppo.group_std_floor = 0`) or by max(std, --floor). Under the sparse reward such
   groups agree and carry nothing; under the dense one they differ a little, and the std makes
   that little as large as a success. (Layouts differ between the saved episodes where a real group
   shares one, so the draw ignores how a layout ties its episodes together.)
"""
import argparse
import json
import pathlib
import random
import sys
import textwrap

import numpy as np

CLASSES = ["success", "never closed", "froze holding", "froze empty", "other"]


def spearman(x, y):
    """Spearman's ρ with average ranks for ties (as reward_model's metrics.rs)."""
    def ranks(v):
        v = np.asarray(v, dtype=float)
        order = np.argsort(v, kind="mergesort")
        r = np.empty(len(v))
        i = 0
        while i < len(v):
            j = i
            while j + 1 < len(v) and v[order[j + 1]] == v[order[i]]:
                j += 1
            r[order[i:j + 1]] = (i + j) / 2.0
            i = j + 1
        return r
    if len(x) < 3:
        return float("nan")
    rx, ry = ranks(x), ranks(y)
    sx, sy = rx.std(), ry.std()
    if sx == 0 or sy == 0:
        return float("nan")
    return float(((rx - rx.mean()) * (ry - ry.mean())).mean() / (sx * sy))


def load(report_path, modes_path):
    report = json.loads(pathlib.Path(report_path).read_text())
    modes = json.loads(pathlib.Path(modes_path).read_text())
    if "episodes" not in modes:
        sys.exit(f"{modes_path}: no per-episode classes (written by an older failure_modes.py: run it again)")
    by_path = {e["path"]: e for e in modes["episodes"]}
    episodes, measures = [], {}
    for e in report["per_episode"]:
        # The report names an episode by its folder joined with its index path.
        mode = next((m for p, m in by_path.items() if e["name"] == p or e["name"].endswith("/" + p)), None)
        cls = mode and mode["class"]
        if mode is not None and "max_lift_cm" in mode:
            measures[e["name"]] = mode
        if cls is None:
            sys.exit(f"{report_path}: episode {e['name']} is not in {modes_path}")
        if (cls == "success") != e["success"]:
            sys.exit(f"{e['name']}: success {e['success']} in the report, class {cls!r} in {modes_path}")
        episodes.append({"class": cls, "phi": np.asarray(e["predicted"], dtype=float),
                         "stage": stage(cls, measures.get(e["name"]))})
    return episodes


# How far an episode got toward lifting its (first) object, from failure_modes.py's replay.
STAGES = ["never closed", "closed > 3 cm away", "closed at it, no lift", "lifted 1-8 cm", "success"]


def stage(cls, m):
    if cls == "success":
        return "success"
    if m is None:
        return None
    if m["close_distance_cm"] is None:
        return "never closed"
    if m["max_lift_cm"] >= 1.0:
        return "lifted 1-8 cm"
    return "closed at it, no lift" if m["close_distance_cm"] <= 3.0 else "closed > 3 cm away"


def shaping_return(e, coef):
    """Σ_t λ (φ(s_{t+1}) − φ(s_t)) with γ = 1; φ(terminal) = 0 for a success."""
    phi = e["phi"]
    end = 0.0 if e["class"] == "success" else phi[-1]
    return coef * (end - phi[0])


def class_table(episodes, coef):
    rows = ["| class | episodes | φ(s_0) | φ(s_T) | max φ | ρ(φ, t) per episode | shaping collected (λ = %g) |" % coef,
            "|---|---|---|---|---|---|---|"]
    for cls in CLASSES:
        es = [e for e in episodes if e["class"] == cls]
        if not es:
            continue
        first = np.mean([e["phi"][0] for e in es])
        last = np.mean([e["phi"][-1] for e in es])
        peak = np.mean([e["phi"].max() for e in es])
        rho = np.nanmean([spearman(e["phi"], np.arange(len(e["phi"]))) for e in es])
        ret = [shaping_return(e, coef) for e in es]
        rows.append(f"| {cls} | {len(es)} | {first:.3f} | {last:.3f} | {peak:.3f} | {rho:.2f} | "
                    f"{np.mean(ret):+.3f} (sd {np.std(ret):.3f}) |")
    return "\n".join(rows)


def stage_table(episodes, coef):
    """φ at the last step by how far the episode got: a progress meter orders the stages."""
    rows = ["| how far it got | episodes | φ(s_T) | max φ | `rprm_potential` pays (λ = %g) | `rprm_peak` pays |" % coef,
            "|---|---|---|---|---|---|"]
    for st in STAGES:
        es = [e for e in episodes if e["stage"] == st]
        if es:
            ret = [shaping_return(e, coef) for e in es]
            peak = [peak_return(e, coef) for e in es]
            rows.append(f"| {st} | {len(es)} | {np.mean([e['phi'][-1] for e in es]):.3f} | "
                        f"{np.mean([e['phi'].max() for e in es]):.3f} | {np.mean(ret):+.3f} (sd {np.std(ret):.3f}) | "
                        f"{np.mean(peak):+.3f} (sd {np.std(peak):.3f}) |")
    failed = [e for e in episodes if e["stage"] not in (None, "success")]
    reached = [STAGES.index(e["stage"]) for e in failed]
    rho = {name: spearman(reached, [f(e["phi"]) for e in failed])
           for name, f in [("φ(s_T)", lambda p: p[-1]), ("max φ", np.max), ("mean φ", np.mean)]}
    rows.append(f"\nAmong the {len(failed)} failures, Spearman's ρ with the stage reached: "
                + ", ".join(f"{k} {v:.2f}" for k, v in rho.items()))
    return "\n".join(rows)


def group_advantages(returns, floor):
    """One group's advantages as trainer::rl::advantages::group_advantages."""
    r = np.asarray(returns, dtype=float)
    std = r.std()
    if std <= 1e-6:
        return np.zeros_like(r)
    return (r - r.mean()) / max(std, floor)


def mass_shares(episodes, coef, p, group_size, groups, seed, floors):
    """Per (reward, std floor): the share of Σ|A| that groups without a success carry, and the
    mean |A| of a failure in such a group against that of a success in a mixed group."""
    successes = [e for e in episodes if e["class"] == "success"]
    failures = [e for e in episodes if e["class"] != "success"]
    out = {}
    pays = {"sparse": lambda e: 0.0, "rprm_potential": lambda e: shaping_return(e, coef),
            "rprm_peak": lambda e: peak_return(e, coef)}
    for reward, pay in pays.items():
        for floor in floors:
            no_success, total, fail_abs, succ_abs = 0.0, 0.0, [], []
            r = random.Random(seed)  # the same groups for every arm
            for _ in range(groups):
                group = [r.choice(successes) if r.random() < p else r.choice(failures) for _ in range(group_size)]
                ret = [(1.0 if e["class"] == "success" else 0.0) + pay(e) for e in group]
                a = np.abs(group_advantages(ret, floor))
                total += a.sum()
                if all(e["class"] != "success" for e in group):
                    no_success += a.sum()
                    fail_abs.extend(a)
                else:
                    succ_abs.extend(a[i] for i, e in enumerate(group) if e["class"] == "success")
            out[(reward, floor)] = (no_success / total if total else 0.0,
                                    float(np.mean(fail_abs)) if fail_abs else 0.0,
                                    float(np.mean(succ_abs)) if succ_abs else 0.0)
    return out


def mass_table(episodes, coef, rates, group_size, groups, seed, floors):
    rows = [f"| success rate p | groups of {group_size} without a success | reward, `ppo.group_std_floor` | "
            "share of Σ|A| in those groups | mean |A| there | mean |A| of a success elsewhere |",
            "|---|---|---|---|---|---|"]
    for p in rates:
        shares = mass_shares(episodes, coef, p, group_size, groups, seed, floors)
        for (reward, floor), (share, fail_a, succ_a) in shares.items():
            rows.append(f"| {p:.2f} | {(1 - p) ** group_size:.0%} | {reward}, {floor:g} | {share:.0%} | "
                        f"{fail_a:.3f} | {succ_a:.3f} |")
    return "\n".join(rows)


def peak_return(e, coef):
    """What `reward.kind = "rprm_peak"` pays an episode: λ (max φ − φ(s_0))."""
    return coef * (e["phi"].max() - e["phi"][0])


def figure(episodes, coef, out):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib not installed: no figure)", file=sys.stderr)
        return
    # By the stage reached where the replay measured it, else by failure class.
    key, names = ("stage", STAGES) if all(e["stage"] for e in episodes) else ("class", CLASSES)
    groups = [(n, [e for e in episodes if e[key] == n]) for n in names]
    groups = [(n, es) for n, es in groups if es]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.4))
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.9, len(groups)))
    for (name, es), colour in zip(groups, colours):
        longest = max(len(e["phi"]) for e in es)
        # Steps that at least 5 episodes of the group reached (a success's tail is a few long ones).
        mean = [np.mean([e["phi"][t] for e in es if len(e["phi"]) > t]) for t in range(longest)
                if sum(len(e["phi"]) > t for e in es) >= min(5, len(es))]
        ax1.plot(mean, color=colour, label=f"{name} ({len(es)})")
    ax1.set_xlabel("step")
    ax1.set_ylabel("predicted progress φ (mean)")
    ax1.set_title("RPRM progress on held-out episodes, by how far they got")
    ax1.legend(fontsize=8)
    pos = np.arange(len(groups))
    for offset, f, label, colour in [(-0.18, shaping_return, "rprm_potential: λ(φ(s_T) − φ(s_0))", "tab:red"),
                                     (0.18, peak_return, "rprm_peak: λ(max φ − φ(s_0))", "tab:blue")]:
        box = ax2.boxplot([[f(e, coef) for e in es] for _, es in groups], positions=pos + offset, widths=0.3,
                          patch_artist=True, showfliers=False)
        for patch in box["boxes"]:
            patch.set_facecolor(colour)
            patch.set_alpha(0.5)
        ax2.plot([], [], color=colour, lw=6, alpha=0.5, label=label)
    ax2.set_xticks(pos, [textwrap.fill(n, 14) for n, _ in groups], fontsize=8)
    ax2.axhline(0, color="black", lw=0.5)
    ax2.set_ylabel(f"shaping an episode collects (λ = {coef:g}, γ = 1)")
    ax2.set_title("what each dense reward pays, with group advantages")
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}", file=sys.stderr)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", required=True, help="STEM.json of `vla-rl rprm eval`")
    ap.add_argument("--modes", required=True, help="the --json of envs/scripts/failure_modes.py")
    ap.add_argument("--out", help="write the figure here (PNG)")
    ap.add_argument("--coef", type=float, default=0.5, help="λ (reward.coef)")
    ap.add_argument("--group-size", type=int, default=8)
    ap.add_argument("--floor", type=float, default=0.3, help="the std floor to compare with none")
    ap.add_argument("--rates", default="", help="success rates p to draw groups at, comma-separated "
                    "(default: 0.09 and the episodes' own)")
    ap.add_argument("--groups", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    episodes = load(a.report, a.modes)
    own = sum(e["class"] == "success" for e in episodes) / len(episodes)
    rates = [float(r) for r in a.rates.split(",")] if a.rates else [0.09, round(own, 2)]
    print(f"{len(episodes)} episodes, {own:.1%} successful\n")
    print(class_table(episodes, a.coef))
    print()
    if any(e["stage"] for e in episodes if e["class"] != "success"):
        print(stage_table(episodes, a.coef))
        print()
    print(mass_table(episodes, a.coef, rates, a.group_size, a.groups, a.seed, (0.0, a.floor)))
    if a.out:
        figure(episodes, a.coef, a.out)


if __name__ == "__main__":
    main()
