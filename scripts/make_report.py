#!/usr/bin/env python3
"""Regenerates docs/results.md from scratch: builds the binary, runs every experiment of
`laco bench suite` (default: the quick suite, 3 seeds), copies the plots to docs/results/
and writes the report with the exact commands, the machine, the model, and a comparison
with the paper's claims computed from the numbers (never typed by hand).

    python3 scripts/make_report.py [--suite quick] [--seeds 3] [--out docs/results/quick]
                                   [--experiments main,ablation:2,...] [--jobs 1] [--stale channel]

Finished runs under --out are kept by `laco bench suite`, so an interrupted report resumes.
The default --out lies inside docs/results/ and its run files and per-experiment JSON and
Markdown are committed with the report: they are the data the report is made from, and a
sweep longer than one sitting (the channel experiment) resumes from them on a fresh clone.
`--stale NAMES` reports those experiments from their committed JSON without running them,
naming the model their runs carry: for a sweep not yet rerun after the model changed.
"""

import argparse
import datetime
import json
import os
import platform
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXPERIMENTS = ["main", "ablation", "depth", "ratio", "latent-steps", "speed", "attention", "channel", "scale"]


def sh(cmd, **kw):
    print("+", " ".join(cmd), file=sys.stderr, flush=True)
    return subprocess.run(cmd, check=True, text=True, capture_output=True, cwd=ROOT, **kw).stdout


def verdict(ok):
    return "**agrees**" if ok else "**does not agree**"


def by_label(rows):
    return {r["label"]: r for r in rows}


def summarise_channel(d, main=None):
    """What the channel sweep shows (the paper has no such experiment): per mode, DS on a
    clean channel (drop 0) and at the harshest setting of each sweep, and whether the worst
    of them is below the clean DS by more than the spread over seeds."""
    rows = d["rows"]
    modes = []
    for r in rows:
        m = r["label"].split(" / ")[0]
        if m not in modes:
            modes.append(m)
    out = ["- The paper does not study the channel; this is what this runtime shows."]
    if main is not None:
        nc = by_label(main["rows"]).get("noncollab")
        if nc:
            out.append(f"- For reference, noncollab (no messages at all) scores DS {nc['ds']['mean']:.2f} ± {nc['ds']['std']:.2f} (main experiment).")
    for m in modes:
        mine = [r for r in rows if r["label"].startswith(m + " / ")]
        clean = next((r for r in mine if r["label"].endswith("/ drop") and r["x"] == 0), None)
        if clean is None:
            continue
        parts = []
        worst = None
        for what, pick in [("drop", max), ("latency ms", max), ("bandwidth Mbit/s", min)]:
            sweep = [r for r in mine if r["label"].endswith("/ " + what) and r["x"] is not None]
            if not sweep:
                continue
            r = next(r for r in sweep if r["x"] == pick(x["x"] for x in sweep))
            parts.append(f"{what} {r['x']:g}: {r['ds']['mean']:.2f}")
            if worst is None or r["ds"]["mean"] < worst["ds"]["mean"]:
                worst = r
        measured = next((r for r in mine if r["label"].endswith("/ latency measured")), None)
        if measured:
            parts.append(f"measured latency: {measured['ds']['mean']:.2f}")
        c = clean["ds"]
        line = f"- `{m}`: clean channel DS {c['mean']:.2f} ± {c['std']:.2f}; " + ", ".join(parts)
        if worst is not None:
            gap = c["mean"] - worst["ds"]["mean"]
            spread = max(c["std"], worst["ds"]["std"])
            where = "below" if gap >= 0 else "above"
            line += (f"; the worst ({worst['label'].split(' / ')[1]} {worst['x']:g}) is {abs(gap):.2f} {where} the clean channel, "
                     + ("more than the spread over seeds." if abs(gap) > spread else f"within the spread over seeds (std up to {spread:.2f}).")
                     )
        # Anywhere in the sweep, not only at its harshest setting: a setting whose DS differs
        # from the clean channel's by more than the spread, and which way.
        off = [r for r in mine if r is not clean
               and abs(r["ds"]["mean"] - c["mean"]) > max(c["std"], r["ds"]["std"])]
        if off:
            line += " Beyond the spread elsewhere in its sweep: " + ", ".join(
                f"{r['label'].split(' / ')[1]}{'' if r['x'] is None else ' ' + format(r['x'], 'g')}: {r['ds']['mean']:.2f} ± {r['ds']['std']:.2f} "
                f"({'above' if r['ds']['mean'] > c['mean'] else 'below'})" for r in off) + "."
        out.append(line)
    return out


def compare_main(d):
    r = by_label(d["rows"])
    out = []
    ds = {k: r[k]["ds"]["mean"] for k in ["noncollab", "language", "visual", "naive-kv", "laco"] if k in r}
    best = max(ds, key=ds.get)
    out.append(f"- Paper: LACO has the highest DS of the paradigms. Here the order by DS is "
               f"{' > '.join(f'{k} ({v:.2f})' for k, v in sorted(ds.items(), key=lambda kv: -kv[1]))}: {verdict(best == 'laco')}.")
    out.append(f"- Paper: every collaboration mode beats noncollab. Here: "
               + ", ".join(f"{k} {'above' if ds[k] > ds['noncollab'] else 'not above'} noncollab" for k in ds if k != "noncollab")
               + f": {verdict(all(ds[k] > ds['noncollab'] for k in ds if k != 'noncollab'))}.")
    lat_l, lat_c = r["language"]["latency_ms"]["mean"], r["laco"]["latency_ms"]["mean"]
    out.append(f"- Paper: language latency is about 20x LACO's (7802 vs 430 ms, ORION). Here {lat_l:.1f} vs {lat_c:.1f} ms "
               f"({lat_l / max(lat_c, 1e-9):.1f}x): {verdict(lat_l > 5 * lat_c)} that it is several times larger.")
    kb_v, kb_c = r["visual"]["payload_kb"]["mean"], r["laco"]["payload_kb"]["mean"]
    saving = 100 * (1 - kb_c / max(kb_v, 1e-9))
    out.append(f"- Paper: LACO's payload is 40-90 % smaller than the visual one. Here {kb_c:.2f} vs {kb_v:.2f} KB "
               f"({saving:.0f} % smaller): {verdict(40 <= saving <= 90)}.")
    return out


def compare_curve(d, name, paper, best_range):
    rows = [r for r in d["rows"] if r["x"] is not None]
    xs = [r["x"] for r in rows]
    ds = [r["ds"]["mean"] for r in rows]
    best = xs[max(range(len(ds)), key=lambda i: ds[i])]
    spread = max(r["ds"]["std"] for r in rows)
    head = f"- Paper: {paper}. Here DS by {name}: " + ", ".join(f"{x:g}: {y:.2f}" for x, y in zip(xs, ds))
    if max(ds) - min(ds) <= max(spread, 0.5):
        return [head + f"; the differences are within the spread over seeds (std up to {spread:.2f}): **cannot tell**."]
    return [head + f"; the best is at {best:g}: {verdict(best_range[0] <= best <= best_range[1])}."]


def compare_ablation(d):
    r = by_label(d["rows"])
    full = r["LACO (ILD + CHSA + SSKD)"]
    # The paper's rows 2-4 each take one module away from full LACO (without ILD, CHSA has
    # no latent queries, so row 2 drops both); row 1 (nothing) is not such a variant.
    variants = {"without SSKD": r["ILD + CHSA (SSKD x)"], "without ILD (and so CHSA)": r["SSKD only (ILD x, CHSA x)"],
                "without CHSA (every prefill token)": r["ILD + SSKD (CHSA x, full)"]}
    ds = {k: v["ds"]["mean"] for k, v in variants.items()}
    worst = min(ds, key=ds.get)
    listed = ", ".join(f"{k} {v:.2f}" for k, v in ds.items())

    def notable(a, b):
        return b["ds"]["mean"] - a["ds"]["mean"] > max(a["ds"]["std"], b["ds"]["std"])

    no_ild, no_chsa = variants["without ILD (and so CHSA)"], variants["without CHSA (every prefill token)"]
    close = abs(full["ds"]["mean"] - no_chsa["ds"]["mean"]) <= max(full["ds"]["std"], no_chsa["ds"]["std"], 1.0)
    return [f"- Paper: of the variants that take one module away from LACO, disabling SSKD costs the most. Here full LACO "
            f"{full['ds']['mean']:.2f}; {listed}: {verdict(worst == 'without SSKD')}.",
            f"- Paper: removing ILD also causes a notable drop. Here {no_ild['ds']['mean']:.2f} without ILD against "
            f"{full['ds']['mean']:.2f} (\"notable\" read as more than the larger std over seeds): {verdict(notable(no_ild, full))}.",
            f"- Paper: CHSA keeps about the DS of the uncompressed cache while sending a fraction of it. Here {full['ds']['mean']:.2f} "
            f"with CHSA ({full['payload_kb']['mean']:.2f} KB) against {no_chsa['ds']['mean']:.2f} without "
            f"({no_chsa['payload_kb']['mean']:.2f} KB; \"about\" read as within the larger std, at least 1 DS): {verdict(close)}.",
            f"- Paper: with no module at all (row 1) DS is lowest. Here {r['none (ILD x, CHSA x, SSKD x)']['ds']['mean']:.2f}: "
            f"{verdict(r['none (ILD x, CHSA x, SSKD x)']['ds']['mean'] <= min(ds.values()))}."]


def compare_speed(d):
    r = {row["mode"]: row for row in d["rows"]}
    s = r["laco"]["speedup_vs_language"]["mean"]
    v = r["laco"]["speedup_vs_visual"]["mean"]
    return [f"- Paper (Fig. 5): LACO is much faster than language and only slightly slower than visual. Here LACO's per-tick "
            f"speed-up is {s:.2f}x against language and {v:.2f}x against visual (\"slightly slower\" read as at most 25 % slower): "
            f"{verdict(s > 1.5 and v >= 0.75)}."]


def compare_attention(d):
    st = d["studies"]
    top10 = sum(s["top_share"][9][1] for s in st) / len(st)
    ent = [sum(s["entropy_full_fusion"][l] for s in st) / len(st) for l in range(st[0]["layers"])]
    u = min(ent[1:-1]) < ent[0] and min(ent[1:-1]) < ent[-1] if len(ent) > 2 else False
    return [f"- Paper (Observation 1): a small share of visual tokens takes most of the attention. Here the top 10 % of observation "
            f"tokens take {top10:.1f} % of the decision query's attention on them: {verdict(top10 > 30)} (uniform would be 10 %).",
            f"- Paper (Observation 2): layer-wise entropy is U-shaped under full fusion. Here e^(l) = " + ", ".join(f"{e:.3f}" for e in ent)
            + f": {verdict(u)}."]


def shown(cmd):
    """A command line as a reader reruns it: `laco ...`, paths relative to the repository."""
    return " ".join(["laco"] + [os.path.relpath(c, ROOT) if c.startswith(ROOT + os.sep) else c for c in cmd[1:]])


def collaboration_picture(laco, figs, work):
    """Records route r00 with LACO (a walker behind a kiosk that the oncoming V1 sees first),
    finds the first tick where V1's sensor detects a scenario hazard that V0's does not, and
    draws that tick. Returns (markdown lines, the commands)."""
    rec = os.path.join(work, "recording")
    shutil.rmtree(rec, ignore_errors=True)
    run = [laco, "run", "--scenario", "r00", "--comm", "laco", "--seed", "0", "--record", rec]
    sh(run)
    route = os.path.join(rec, "r00")
    ticks = [json.loads(l) for l in open(os.path.join(route, "ticks.jsonl")) if l.strip()]
    v2v = [json.loads(l) for l in open(os.path.join(route, "v2v.jsonl")) if l.strip()]
    moment = next((t for t in ticks if len(t["cavs"]) > 1 and t["cavs"][1].get("hazards", 0) > 0
                   and t["cavs"][0].get("hazards", 0) == 0), None)
    cmds = [shown(run)]
    if moment is None:
        return ["No tick of this recording has a hazard seen by V1 only; no picture.", ""], cmds
    tick = moment["tick"]
    frames = os.path.join(work, "frames")
    shutil.rmtree(frames, ignore_errors=True)
    draw = [laco, "render", route, "--frames", frames, "--from", str(tick), "--to", str(tick), "--every", "1", "--px-per-m", "6"]
    sh(draw)
    cmds.append(shown(draw))
    shutil.copy(os.path.join(frames, f"frame_{tick:05d}.png"), os.path.join(figs, "collaboration.png"))
    got = [m for m in v2v if m["receiver"] == 0 and m["fate"] == "deliver" and m["tick"] <= tick]
    v0, v1 = moment["cavs"][0], moment["cavs"][1]
    text = [f"Tick {tick} ({moment['time_s']:.1f} s) of route r00: V1's sensor detects {v1['hazards']} scenario hazard(s) that V0's "
            f"does not; V0 drives at {v0['speed']:.1f} m/s and has received {len(got)} LACO payloads from V1 so far. "
            "V0 is orange, V1 green, the scenario's hazard ringed red, sensor coverage pale yellow, and a line "
            "joins sender and receiver for every payload readable at that tick.", "",
            "![collaboration moment](results/collaboration.png)", ""]
    return text, cmds


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--suite", default="quick")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", default=None)
    ap.add_argument("--experiments", default=",".join(EXPERIMENTS))
    # One run at a time by default: runs side by side on a small machine inflate each
    # other's latencies and wall times.
    ap.add_argument("--jobs", type=int, default=1)
    # Experiments (named in --experiments) whose committed OUT/<name>.json is reported as it
    # is, without running: for a sweep longer than one sitting that has not been rerun since
    # the model changed. The report names the model its runs carry.
    ap.add_argument("--stale", default="")
    a = ap.parse_args()
    out = a.out or os.path.join("docs", "results", a.suite)
    stale = [e for e in a.stale.split(",") if e]
    unknown = [e for e in stale if e not in [i.partition(":")[0] for i in a.experiments.split(",")]]
    if unknown:
        sys.exit(f"--stale names {', '.join(unknown)}, which --experiments does not list")
    sh(["cargo", "build", "--release", "-p", "laco-cli"])
    laco = os.path.join(ROOT, "target", "release", "laco")
    info = sh([laco, "model", "info"])
    fingerprint = next(l.split()[1] for l in info.splitlines() if l.startswith("fingerprint"))
    results = {}
    shared = []
    stale_models = {}
    for item in a.experiments.split(","):
        # `NAME:J` runs that experiment J runs at a time (one candle thread each), for the
        # sweeps whose latency and wall-time columns do not matter to their question.
        exp, _, jobs = item.partition(":")
        jobs = int(jobs) if jobs else a.jobs
        threads = ["--threads", "1"] if jobs > 1 else []
        cmd = [laco] + threads + ["bench", "suite", "--experiment", exp, "--suite", a.suite, "--seeds", str(a.seeds), "--out", out, "--jobs", str(jobs), "--json"]
        if jobs > 1:
            shared.append(exp)
        if exp in stale:
            path = os.path.join(ROOT, out, f"{exp}.json")
            try:
                with open(path) as f:
                    d = json.load(f)
            except (OSError, ValueError) as e:
                sys.exit(f"--stale {exp}: cannot read {path}: {e}")
            models = sorted({r.get("model", "unknown") for r in d.get("runs", [])})
            if models == [fingerprint]:
                sys.exit(f"--stale {exp}: its runs are already the shipped model's ({fingerprint}); run it instead")
            stale_models[exp] = models
            results[exp] = (d, " ".join(["laco"] + cmd[1:]))
            continue
        results[exp] = (json.loads(sh(cmd)), " ".join(["laco"] + cmd[1:]))
    figs = os.path.join(ROOT, "docs", "results")
    os.makedirs(figs, exist_ok=True)
    for f in os.listdir(os.path.join(ROOT, out)):
        if f.endswith(".png"):
            shutil.copy(os.path.join(ROOT, out, f), os.path.join(figs, f))
    commit = sh(["git", "rev-parse", "HEAD"]).strip()
    lines = [
        "# Results: the paper's experiments on this runtime",
        "",
        f"Generated by `python3 scripts/make_report.py --suite {a.suite} --seeds {a.seeds} --experiments {a.experiments} --jobs {a.jobs}"
        + (f" --stale {a.stale}" if stale else "") + "` on "
        f"{datetime.date.today().isoformat()} at commit `{commit[:12]}`; do not edit by hand.",
        "",
        f"Machine: {platform.platform()}, {os.cpu_count()} cores. Model (`laco model info`):",
        "",
        "```", info.strip(), "```", "",
    ]
    if shared:
        lines += ["Ran several runs side by side (`--jobs` > 1, see each command): " + ", ".join(f"`{e}`" for e in shared)
                  + ". Their DS and RC are what they would be alone (the simulator does not depend on wall-clock time), "
                  "but their latency and wall-time columns carry the load of the runs beside them; read time from the "
                  "experiments that ran one at a time."
                  + (" The channel sweep's measured-latency rows are the exception: `laco bench suite` runs each of them "
                     "alone (no other run beside it), since their delays are the payloads' measured generation times."
                     if "channel" in shared else ""), ""]
    compare = {
        "main": compare_main,
        "ablation": compare_ablation,
        "depth": lambda d: compare_curve(d, "SSKD depth %", "DS is best at a shallow depth (10-30 %) and worst at full depth", (5, 30)),
        "ratio": lambda d: compare_curve(d, "CHSA retention %", "DS plateaus around 30 % retention", (20, 50)),
        "latent-steps": lambda d: compare_curve(d, "latent steps", "a moderate number of latent steps (about 10) is best", (5, 20)),
        "speed": compare_speed,
        "attention": compare_attention,
        # noncollab's DS as a reference only when both come from the same model
        "channel": lambda d: summarise_channel(d, results["main"][0] if "main" in results
                                               and stale_models.get("main") == stale_models.get("channel") else None),
    }
    missing = [e for e in EXPERIMENTS if e not in results]
    if missing:
        lines += ["**Not in this report yet:** " + ", ".join(f"`{e}`" for e in missing)
                  + " (not run for it; `python3 scripts/make_report.py` with no `--experiments` runs them all, "
                  "reusing the finished runs under `--out`).", ""]
    if stale_models:
        lines += ["**Not rerun with this model:** " + ", ".join(
            f"`{e}` (its runs carry model {', '.join(f'`{m}`' for m in ms)})" for e, ms in stale_models.items())
            + f". Those sections are the committed results of an earlier shipped model, not of `{fingerprint}`; "
            "rerunning the command without `--stale` reruns them (the sweep repeats every run whose model differs).", ""]
    for exp, (d, cmd) in results.items():
        lines += [f"## `{exp}`", "", f"```sh\n{cmd}\n```", ""]
        if exp in stale_models:
            lines += [f"> Not rerun with the shipped model: these runs are model {', '.join(f'`{m}`' for m in stale_models[exp])}'s.", ""]
        md = open(os.path.join(ROOT, out, f"{exp}.md")).read()
        lines += [md.strip(), ""]
        for f in sorted(os.listdir(figs)):
            if f.startswith(exp) and f.endswith(".png"):
                lines += [f"![{f}](results/{f})", ""]
        if exp in compare:
            try:
                lines += ["What it shows:" if exp == "channel" else "Against the paper:", ""] + compare[exp](d) + [""]
            except (KeyError, ValueError, ZeroDivisionError) as e:
                lines += [f"(no comparison: {e!r})", ""]
    pic, cmds = collaboration_picture(laco, figs, os.path.join(ROOT, out))
    lines += ["## A collaboration moment", "", "```sh\n" + "\n".join(cmds) + "\n```", ""] + pic
    with open(os.path.join(ROOT, "docs", "results.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("wrote docs/results.md", file=sys.stderr)


if __name__ == "__main__":
    main()
