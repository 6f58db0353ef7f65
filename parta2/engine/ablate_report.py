"""The report half of ``parta2 ablate``: comparisons against the paper and the Markdown table.

:func:`compare` pairs every setting with its reference (``Setting.reference``), takes our
difference on each metric and the paper's on the same quantity, and gives a verdict
("same direction", "opposite direction", "within noise" of the seed-to-seed spread of
``full`` vs ``full_seed1``, or why nothing can be compared); :func:`render_markdown`
writes ``ablation.md`` from ``ablation.json``'s content. No training here: see
``parta2.engine.ablate``.
"""

from __future__ import annotations

import math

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


def _verdict(ours: float | None, paper: float, noise: float | None, both_zero: bool) -> str:
    if ours is None:
        return "not measured"
    if both_zero:
        return "no signal (both 0)"
    if noise is not None and abs(ours) <= noise:
        return "within noise"
    if abs(paper) < 1e-9:
        return "paper: no change; ours moves"
    return "same direction" if (ours > 0) == (paper > 0) else "opposite direction"


def _sentence(c: dict, what: str) -> str:
    p_delta, o_delta, verdict, noise = c["paper_delta"], c["ours_delta"], c["verdict"], c["noise"]
    extra = f" R40, {_d(c['ours_delta_r11'])} R11" if c["ours_delta_r11"] is not None else ""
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

    Returns:
        (comparisons, noise): one dict per compared quantity with the paper's and our
        values, differences (ours: R40; also R11 for AP), a verdict and a sentence;
        ``noise`` the absolute ``full_seed1 - full`` difference of each quantity's R40
        number (None without the replicate or the number).
    """
    full, rep = records.get("full"), records.get("full_seed1")
    noise: dict[str, float | None] = {}
    out: list[dict] = []
    for s in SETTINGS:
        if s.name not in records or s.paper is None or s.reference is None:
            continue
        ref, rec = records.get(s.reference), records[s.name]
        what = f"{s.name} vs {s.reference} ({s.paper.table})"
        for label, qty, p_ref, p_set, key, key11 in _quantities(s.paper, s.paper_reference):
            if qty not in noise:
                a, b = _metric(full, key), _metric(rep, key)
                noise[qty] = abs(b - a) if a is not None and b is not None else None
            a, b = _metric(ref, key), _metric(rec, key)
            a11, b11 = (_metric(ref, key11), _metric(rec, key11)) if key11 else (None, None)
            delta = b - a if a is not None and b is not None else None
            c = {
                "setting": s.name, "reference": s.reference, "table": s.paper.table,
                "quantity": qty, "label": label, "metric": key, "paper_reference": p_ref,
                "paper_setting": p_set, "paper_delta": p_set - p_ref, "ours_reference": a,
                "ours_setting": b, "ours_delta": delta,
                "ours_delta_r11": b11 - a11 if a11 is not None and b11 is not None else None,
                "noise": noise[qty],
                "verdict": _verdict(delta, p_set - p_ref, noise[qty], a == 0.0 and b == 0.0),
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
        "(|full_seed1 − full|).",
        "",
        "| setting | paper row | paper Car 3D mod | paper Δ | ours 3D mod R40 | R11 "
        "| 3D mod @0.5 R40 | BEV mod R40 | recall@100 0.7 / 0.5 | ours Δ R40 (R11) | Δ @0.5 "
        "| verdict 0.7 | verdict @0.5 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, rec in records.items():
        s = _BY_NAME.get(name)
        c, c05 = car.get(name), car05.get(name)
        paper = s.paper if s is not None else None
        p_row = f"{paper.table}: {paper.row}" if paper else "—"
        p_ap = f"{paper.car_3d[1]:.2f}" if paper else "—"
        if c is not None:
            p_delta = _d(c["paper_delta"])
            o_delta = f"{_d(c['ours_delta'])} ({_d(c['ours_delta_r11'])})"
            o05 = _d(c05["ours_delta"]) if c05 else "n/a"
            verdict, v05 = c["verdict"], c05["verdict"] if c05 else "n/a"
        elif name == "full_seed1":
            full = records.get("full")

            def spread(key, rec=rec, full=full):
                a, b = _metric(full, key), _metric(rec, key)
                return _d(b - a) if a is not None and b is not None else "n/a"

            p_delta, o_delta, o05 = "—", spread(_METRICS["3d_r40"]), spread(_METRICS["3d05_r40"])
            verdict = v05 = "seed spread"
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
    lines += ["", "Seed spread (|full_seed1 − full|, one pair): "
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
