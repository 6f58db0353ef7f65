"""The report half of ``parta2 ablate``: comparisons against the paper and the Markdown table.

:func:`compare` pairs every setting with its reference (``Setting.reference``), takes our
difference on each metric and the paper's on the same quantity, and gives a verdict
("same direction", "opposite direction", "within noise" of the seed-to-seed spread of
``full`` vs ``full_seed1``, or why nothing can be compared); :func:`render_markdown`
writes ``ablation.md`` from ``ablation.json``'s content. No training here: see
``parta2.engine.ablate``.

Seed replicates. A record keyed ``<setting>_seed<k>`` (``parta2 ablate --seeds``) is
that setting trained with ``train.seed=k``; it is paired with its reference at the same
seed (``fc_seed1`` with ``full_seed1``, ``stage1_no_part_seed1`` with ``stage1_seed1``).
A comparison then takes the mean of the paired differences, and a verdict needs every
pair to move the same way; the spread is the range of ``full`` over its seeds.
"""

from __future__ import annotations

import math
import re

from parta2.engine.ablate_settings import _BY_NAME, CAR, FULL_T6, SETTINGS, PaperRow


def _metric(rec: dict | None, key: str) -> float | None:
    if rec is None:
        return None
    v = rec.get("flat", {}).get(key)
    return float(v) if v is not None and math.isfinite(float(v)) else None


_METRICS = {  # name in the comparisons -> flat metric key
    "3d_r40": f"{CAR}/AP_R40/3d/moderate",
    "3d_r11": f"{CAR}/AP_R11/3d/moderate",
    "3d05_r40": f"{CAR}@relaxed/AP_R40/3d/moderate",
    "3d05_r11": f"{CAR}@relaxed/AP_R11/3d/moderate",
    "bev_r40": f"{CAR}/AP_R40/bev/moderate",
    "recall": f"recall/{CAR}/0.7/100",
    "recall05": f"recall/{CAR}/0.5/100",
}
_OTHERS = ("Cyclist", "Pedestrian")
#: signal-carrying verdicts (the others say why there is nothing to compare)
_MEASURED = ("same direction", "opposite direction", "within noise")
_SEED_SUFFIX = re.compile(r"^(?P<base>.+)_seed(?P<seed>\d+)$")


def split_seed(key: str) -> tuple[str, int | None]:
    """(setting name, seed or None) of a record key: ``"fc_seed1"`` -> ``("fc", 1)``;
    ``"full_seed1"`` -> ``("full", 1)`` (the registered replicate is the reference at
    seed 1); ``"fc"`` -> ``("fc", None)``. Inverse: :func:`seed_key`."""
    m = _SEED_SUFFIX.match(key)
    if m and m["base"] in _BY_NAME:
        return m["base"], int(m["seed"])
    return key, None


def seed_key(name: str, seed: int | None) -> str:
    """The record key of setting ``name`` at ``seed`` (None: the config's own seed)."""
    return name if seed is None else f"{name}_seed{seed}"


def seed_order(seed: int | None) -> int:
    """Sort key: the config's own seed first, then the replicates by seed."""
    return -1 if seed is None else seed


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def _verdict(ours: float | None, paper: float, noise: float | None, both_zero: bool,
             per_seed: tuple[float, ...] = ()) -> str:
    if ours is None:
        return "not measured"
    if both_zero:
        return "no signal (both 0)"
    if noise is not None and abs(ours) <= noise:
        return "within noise"
    if len({d > 0 for d in per_seed if d != 0.0}) > 1:
        return "within noise"  # the seeds disagree on the sign
    if abs(paper) < 1e-9:
        return "paper: no change; ours moves"
    return "same direction" if (ours > 0) == (paper > 0) else "opposite direction"


def _sentence(c: dict, what: str) -> str:
    p_delta, o_delta, verdict, noise = c["paper_delta"], c["ours_delta"], c["verdict"], c["noise"]
    extra = f" R40, {_d(c['ours_delta_r11'])} R11" if c["ours_delta_r11"] is not None else ""
    seeds = c.get("ours_deltas") or []
    if len(seeds) > 1:
        extra += (f"; mean of {len(seeds)} seeds, per seed "
                  + ", ".join(_d(d) for d in seeds))
    ours = (f"we measure {format_value(c['ours_reference'])} -> {format_value(c['ours_setting'])} "
            f"({_d(o_delta)}{extra})" if o_delta is not None else "we have no number")
    size = ""
    if verdict == "same direction" and abs(p_delta) > 1e-9:
        size = f", {abs(o_delta) / abs(p_delta):.1f}x the paper's size"
    yard = f" (seed spread {noise:.2f})" if noise is not None else " (no seed replicate run)"
    tail = yard if verdict in _MEASURED else ""
    return (f"{what}, {c['label']}: the paper goes {c['paper_reference']:.2f} -> "
            f"{c['paper_setting']:.2f} ({_d(p_delta)}); {ours}: {verdict}{size}{tail}.")


def _quantities(pp: PaperRow, pr: PaperRow) -> list[tuple[str, str, float, float, str, str]]:
    """(label, quantity, paper reference, paper setting, our R40 key, our R11 key or "")."""
    q = [("Car 3D AP moderate (IoU 0.7)", "car_3d", pr.car_3d[1], pp.car_3d[1],
          _METRICS["3d_r40"], _METRICS["3d_r11"]),
         ("Car 3D AP moderate at IoU 0.5 (ours; the paper's Δ is at 0.7)", "car_3d_iou05",
          pr.car_3d[1], pp.car_3d[1], _METRICS["3d05_r40"], _METRICS["3d05_r11"])]
    if pp.recall_100 is not None and pr.recall_100 is not None:
        q += [("Car recall@100 RoIs (IoU 0.7)", "recall", pr.recall_100, pp.recall_100,
               _METRICS["recall"], ""),
              ("Car recall@100 RoIs at IoU 0.5 (ours; the paper's Δ is at 0.7)", "recall_iou05",
               pr.recall_100, pp.recall_100, _METRICS["recall05"], "")]
    for c in _OTHERS:
        if c in pp.other and c in pr.other:
            q.append((f"{c} 3D AP moderate (IoU 0.5)", c.lower() + "_3d", pr.other[c][1],
                      pp.other[c][1], f"{c}/AP_R40/3d/moderate", f"{c}/AP_R11/3d/moderate"))
    return q


def compare(records: dict[str, dict]) -> tuple[list[dict], dict]:
    """Every (setting, reference) pair of ``records`` against the paper, from measured numbers.

    Quantities: Car 3D AP moderate at the paper's IoU 0.7 and, because short runs
    often have no detection at 0.7 yet, at IoU 0.5 (KITTI's relaxed overlap) — its
    direction compared with the paper's 0.7 difference; proposal recall with 100 RoIs
    (IoU 0.7 and 0.5) where the paper gives recall (Tables 6/1, 7); Cyclist and
    Pedestrian 3D AP where it gives them (Table 6).

    Args:
        records: by key: a setting's name, or ``<name>_seed<k>`` for its seed replicates
            (module doc).

    Returns:
        (comparisons, noise): one dict per compared quantity with the paper's and our
        values, differences (ours: R40, the mean over the seeds with both runs; also
        R11), the per-seed differences (``ours_deltas``, base seed first), a verdict and a
        sentence; ``noise`` the range of each quantity's R40 number over ``full``'s seeds
        (``|full_seed1 - full|`` for two; None with fewer than two or no number).
    """
    by_setting: dict[str, dict[int | None, dict]] = {}
    for key, rec in records.items():
        base, seed = split_seed(key)
        by_setting.setdefault(base, {})[seed] = rec
    fulls = list(by_setting.get("full", {}).values())
    noise: dict[str, float | None] = {}
    out: list[dict] = []
    for s in SETTINGS:
        if s.name not in by_setting or s.paper is None or s.reference is None:
            continue
        runs, refs = by_setting[s.name], by_setting.get(s.reference, {})
        pairs = [(refs.get(k), runs[k]) for k in sorted(runs, key=seed_order)
                 if k in refs or k is None] or [(None, next(iter(runs.values())))]
        what = f"{s.name} vs {s.reference} ({s.paper.table})"
        for label, qty, p_ref, p_set, key, key11 in _quantities(s.paper, s.paper_reference):
            if qty not in noise:
                vals = [v for v in (_metric(r, key) for r in fulls) if v is not None]
                noise[qty] = max(vals) - min(vals) if len(vals) > 1 else None
            got = [(_metric(ref, key), _metric(rec, key)) for ref, rec in pairs]
            got = [(a, b) for a, b in got if a is not None and b is not None]
            got11 = [(_metric(ref, key11), _metric(rec, key11)) for ref, rec in pairs] if key11 else []
            got11 = [(a, b) for a, b in got11 if a is not None and b is not None]
            deltas = [b - a for a, b in got]
            a = _mean([x for x, _ in got]) if got else _metric(pairs[0][0], key)
            b = _mean([y for _, y in got]) if got else _metric(pairs[0][1], key)
            delta = _mean(deltas) if deltas else None
            both_zero = bool(got) and all(x == 0.0 and y == 0.0 for x, y in got)
            c = {
                "setting": s.name, "reference": s.reference, "table": s.paper.table,
                "quantity": qty, "label": label, "metric": key, "paper_reference": p_ref,
                "paper_setting": p_set, "paper_delta": p_set - p_ref, "ours_reference": a,
                "ours_setting": b, "ours_delta": delta, "ours_deltas": deltas,
                "ours_delta_r11": _mean([y - x for x, y in got11]) if got11 else None,
                "noise": noise[qty],
                "verdict": _verdict(delta, p_set - p_ref, noise[qty], both_zero, tuple(deltas)),
            }
            c["sentence"] = _sentence(c, what)
            out.append(c)
    return out, noise


def summary(comparisons: list[dict]) -> str:
    """One generated sentence: how many comparisons move as the paper's, per quantity."""
    parts = []
    for qty in dict.fromkeys(c["quantity"] for c in comparisons):
        cs = [c for c in comparisons if c["quantity"] == qty]
        counts = {v: sum(c["verdict"] == v for c in cs) for v in dict.fromkeys(
            c["verdict"] for c in cs)}
        parts.append(f"{cs[0]['label']}: " + ", ".join(f"{n} {v}" for v, n in counts.items())
                     + f" (of {len(cs)})")
    return "; ".join(parts) + "." if parts else "No comparison yet."


# --------------------------------------------------------------------------- the report


def format_value(v: float | None) -> str:
    """A metric with two decimals, or ``n/a`` when it was not measured."""
    return "n/a" if v is None else f"{v:.2f}"


def _d(v: float | None) -> str:
    return "n/a" if v is None else f"{v:+.2f}"


def render_markdown(result: dict) -> str:
    """``ablation.md`` from an ``ablation.json`` content (pure: numbers in, text out)."""
    meta, records, comps = result["meta"], result["settings"], result["comparisons"]
    car = {c["setting"]: c for c in comps if c["quantity"] == "car_3d"}
    car05 = {c["setting"]: c for c in comps if c["quantity"] == "car_3d_iou05"}
    sched = meta.get("schedule_steps")
    lines = [
        "# Part-A² ablations on the synthetic world",
        "",
        f"Data `{meta['data']}` ({meta['train_frames']} train / {meta['val_frames']} val frames); "
        f"{meta['budget']} training steps per setting (batch {meta['batch_size']}, seed "
        f"{meta['seed']}"
        + (f"; replicates with `--seeds {','.join(str(k) for k in meta['seeds'])}`"
           if len(meta.get("seeds") or []) > 1 else "")
        + (f"; the cosine lr schedule spans {sched} steps, training stops at the budget"
           if sched and sched != meta["budget"] else "")
        + f"); base config `{meta['base_config']}`"
        + (f", `--set {' '.join(meta['overrides'])}`" if meta["overrides"] else "") + ".",
        f"Machine: {meta['machine']}; {meta['date']}."
        + ("" if meta.get("finished") else " **Partial: the ablation is still running.**"),
        "",
        "Paper: Car 3D AP (IoU 0.7), KITTI *val*, moderate, 11 recall positions (the paper's "
        "protocol), tables numbered as in the paper's LaTeX source. Ours: the same metric on "
        "the synthetic val split, R40 (and R11), plus 3D AP at IoU 0.5 (KITTI's relaxed "
        "overlap) because short runs may have no detection at 0.7 yet; BEV is R40 at 0.7; "
        "recall is the stage-I proposal recall with 100 RoIs at 3D IoU 0.7 / 0.5. Δ is "
        "setting − reference of the same table; a verdict compares the sign of our Δ (R40) "
        "with the paper's Δ (at 0.7), \"within noise\" when |Δ| is at most the seed spread "
        "(the range of `full` over its seeds, |full_seed1 − full| for two) or when the seeds "
        "disagree on its sign. A `_seed<k>` row is that setting at `train.seed=k`, compared "
        "with its reference at the same seed; the setting's own row then gives the mean Δ.",
        "",
        "| setting | paper row | paper Car 3D mod | paper Δ | ours 3D mod R40 | R11 "
        "| 3D mod @0.5 R40 | BEV mod R40 | recall@100 0.7 / 0.5 | ours Δ R40 (R11) | Δ @0.5 "
        "| verdict 0.7 | verdict @0.5 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rec in records.items():
        base, seed = split_seed(name)
        s = _BY_NAME.get(base)
        c, c05 = car.get(base), car05.get(base)
        paper = s.paper if s is not None else None
        p_row = f"{paper.table}: {paper.row}" if paper else "—"
        p_ap = f"{paper.car_3d[1]:.2f}" if paper else "—"

        def diff(key, rec=rec, other=None):
            a, b = _metric(other, key), _metric(rec, key)
            return _d(b - a) if a is not None and b is not None else "n/a"

        if c is not None and seed is None:
            n = len(c["ours_deltas"])
            p_delta = _d(c["paper_delta"])
            o_delta = (f"{_d(c['ours_delta'])} ({_d(c['ours_delta_r11'])})"
                       + (f", mean of {n} seeds" if n > 1 else ""))
            o05 = _d(c05["ours_delta"]) if c05 else "n/a"
            verdict, v05 = c["verdict"], c05["verdict"] if c05 else "n/a"
        elif seed is not None and base == "full":
            full = records.get("full")
            p_delta = "—"
            o_delta, o05 = diff(_METRICS["3d_r40"], other=full), diff(_METRICS["3d05_r40"], other=full)
            verdict = v05 = "seed spread"
        elif seed is not None and s is not None and s.reference is not None:
            ref_key = seed_key(s.reference, seed)
            ref = records.get(ref_key)
            p_delta = _d(c["paper_delta"]) if c is not None else "—"
            o_delta, o05 = diff(_METRICS["3d_r40"], other=ref), diff(_METRICS["3d05_r40"], other=ref)
            o_delta += f" vs `{ref_key}`"
            verdict = v05 = f"seed replicate (mean in `{base}`)"
        else:
            p_delta, o_delta, o05, verdict, v05 = "—", "—", "—", "reference", "reference"
        m = {k: format_value(_metric(rec, key)) for k, key in _METRICS.items()}
        lines.append(
            f"| `{name}` | {p_row} | {p_ap} | {p_delta} | {m['3d_r40']} | {m['3d_r11']} "
            f"| {m['3d05_r40']} | {m['bev_r40']} | {m['recall']} / {m['recall05']} "
            f"| {o_delta} | {o05} | {verdict} | {v05} |")
    lines += ["", "Summary (generated): " + summary(comps)]
    lines += ["", "## Row by row", ""]
    lines += [f"- {c['sentence']}" for c in comps] or ["- (no comparison yet)"]
    noise = result.get("noise") or {}
    n_full = sum(split_seed(k)[0] == "full" for k in records)
    lines += ["", f"Seed spread (range of `full` over {n_full} seed(s)): "
              + ", ".join(f"{k} {format_value(v)}" for k, v in noise.items()) + "."]
    other = [n for n, r in records.items()
             if any(k.startswith(("Pedestrian/", "Cyclist/")) for k in r.get("flat", {}))]
    if other:
        lines += ["", "## Other classes (3D AP moderate, R40; paper Table 6: R11, IoU 0.5)", "",
                  "| setting | Cyclist | Pedestrian | paper Cyclist | paper Pedestrian |",
                  "|---|---|---|---|---|"]
        for n in other:
            s = _BY_NAME.get(n)
            po = s.paper.other if s is not None and s.paper is not None else {}
            if n == "full":
                po = FULL_T6.other
            pc = format_value(po["Cyclist"][1]) if "Cyclist" in po else "—"
            pp = format_value(po["Pedestrian"][1]) if "Pedestrian" in po else "—"
            lines.append(f"| `{n}` | {format_value(_metric(records[n], 'Cyclist/AP_R40/3d/moderate'))} | "
                         f"{format_value(_metric(records[n], 'Pedestrian/AP_R40/3d/moderate'))} | {pc} | "
                         f"{pp} |")
    lines += ["", "## Cost", "", "| setting | switches | steps | training s | s/step | "
              "eval s/frame | parameters |", "|---|---|---|---|---|---|---|"]
    for n, r in records.items():
        sw = ", ".join(f"`{o}`" for o in r.get("overrides", [])) or (
            "free model section" if r.get("variant") == "free" else "—")
        if r.get("variant") == "free" and r.get("overrides"):
            sw = "free model section, " + sw
        lines.append(f"| `{n}` | {sw} | {r.get('steps')} | {format_value(r.get('train_seconds'))} | "
                     f"{format_value(r.get('seconds_per_step'))} | {format_value(r.get('seconds_per_frame'))} | "
                     f"{r.get('num_parameters', 'n/a')} |")
    return "\n".join(lines)
