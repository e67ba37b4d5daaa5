"""The shifted-set part of report v3: ``shift`` and ``shift_summary`` in report.json, the shift tables of report.md,
and reading them back for the gate.

Per set ``NAME`` (``pipeline/shift.py``): ``shift.NAME.baseline`` and ``shift.NAME.candidates.C`` hold the metric
keys of the in-domain figures (``esa``, ``e_q_deg``, ``e_q_deg_median``, ``e_t_rel``, ``e_t_m``, ``n_images``,
``by_distance``) plus ``esa_se``, the standard error of the mean ESA over the set's images; a candidate also has
``degradation`` against the baseline on the same images (``esa_rel``, ``esa_abs``, ``e_q_deg_abs``,
``e_t_rel_abs``, and ``esa_rel_se``, paired per image, as the in-domain degradation). ``shift.NAME.g_factor`` is
``{baseline: G, candidates: {C: G}}``, the paper's generalisation factor G = E_shift / E_in-domain of each model
(the in-domain ESA being the model's own: the baseline's in torch, a candidate's in onnxruntime), with its
standard error in ``g_factor_se`` (the two sets are independent: delta method). ``shift_summary`` is what the gate
reads: per candidate, the worst set (largest ``esa_rel``), its ``esa_rel`` and SE, the mean shifted ESA and the
mean G over the sets; the same means for the baseline.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from murso_edge.errors import UserError
from murso_edge.metrics.esa import g_factor

SHIFT_VERSION = 3  # the report format_version that added ``shift`` and ``shift_summary``


def esa_se(scores: np.ndarray | None) -> float | None:
    """Standard error of a mean ESA from its per-image scores (None below two images)."""
    if scores is None or len(scores) < 2:
        return None
    s = np.asarray(scores, np.float64)
    return float(s.std(ddof=1) / math.sqrt(len(s)))


def g_factor_se(e_shift: float, se_shift: float | None, e_in: float, se_in: float | None) -> float | None:
    """SE of G = E_shift / E_in when the two means come from independent image sets (first-order delta method)."""
    if se_shift is None or se_in is None or not (e_shift > 0 and e_in > 0):
        return None
    return g_factor(e_shift, e_in) * math.hypot(se_shift / e_shift, se_in / e_in)


def _metrics(res: dict[str, Any]) -> dict[str, Any]:
    from murso_edge.pipeline.report import metrics_of

    return {**metrics_of(res), "esa_se": esa_se(res["per_image"]["score"])}


def shift_section(
    results: list[tuple[Any, dict[str, Any], dict[str, dict[str, Any]]]],
    in_domain: dict[str, tuple[float, np.ndarray | None]],
    baseline_in_domain: tuple[float, np.ndarray | None],
) -> tuple[dict[str, Any], dict[str, Any] | None]:
    """``(shift, shift_summary)`` of the report.

    ``results``: per set, ``(ShiftSet, baseline result, {candidate: result})`` (``score_predictions`` results,
    ``per_image`` included); ``in_domain``: each candidate's in-domain ``(esa, per-image scores)``;
    ``baseline_in_domain``: the baseline's."""
    from murso_edge.pipeline.report import degradation

    shift: dict[str, Any] = {}
    b_in, b_in_scores = baseline_in_domain
    b_in_se = esa_se(b_in_scores)
    for s, base_res, cand_res in results:
        base = _metrics(base_res)
        b_scores = base_res["per_image"]["score"]
        cands: dict[str, Any] = {}
        g = {"baseline": g_factor(base["esa"], b_in), "candidates": {}}
        g_se = {"baseline": g_factor_se(base["esa"], base["esa_se"], b_in, b_in_se), "candidates": {}}
        for c, res in cand_res.items():
            m = _metrics(res)
            m["degradation"] = degradation(m, base, res["per_image"]["score"], b_scores)
            cands[c] = m
            c_in, c_in_scores = in_domain[c]
            g["candidates"][c] = g_factor(m["esa"], c_in)
            g_se["candidates"][c] = g_factor_se(m["esa"], m["esa_se"], c_in, esa_se(c_in_scores))
        shift[s.name] = {
            "description": s.description,
            "source": s.record(),
            "baseline": base,
            "candidates": cands,
            "g_factor": g,
            "g_factor_se": g_se,
        }
    summary = summarise(shift)
    if summary is not None:
        summary["in_domain_esa_se"] = {
            "baseline": b_in_se,
            "candidates": {c: esa_se(sc) for c, (_, sc) in in_domain.items()},
        }
    return shift, summary


def summarise(shift: dict[str, Any]) -> dict[str, Any] | None:
    """``shift_summary`` from the per-set figures (None without sets): see the module docstring."""
    if not shift:
        return None
    sets = list(shift)
    first = shift[sets[0]]
    out: dict[str, Any] = {
        "sets": sets,
        "baseline": {
            "mean_esa": float(np.mean([shift[k]["baseline"]["esa"] for k in sets])),
            "mean_g": float(np.mean([shift[k]["g_factor"]["baseline"] for k in sets])),
        },
        "candidates": {},
    }
    for c in first["candidates"]:
        worst = max(sets, key=lambda k: shift[k]["candidates"][c]["degradation"]["esa_rel"])
        wd = shift[worst]["candidates"][c]["degradation"]
        out["candidates"][c] = {
            "worst_set": worst,
            "worst_esa_rel": wd["esa_rel"],
            "worst_esa_rel_se": wd.get("esa_rel_se"),
            "mean_esa": float(np.mean([shift[k]["candidates"][c]["esa"] for k in sets])),
            "mean_g": float(np.mean([shift[k]["g_factor"]["candidates"][c] for k in sets])),
        }
    return out


# ------------------------------------------------------------------------------------------------ report.md


def _pm(v: float, se: float | None, fmt: str = ".4f") -> str:
    return f"{v:{fmt}}" + (f" +/- {se:{fmt}}" if isinstance(se, float) else "")


def _pct(d: dict[str, Any]) -> str:
    se, v = d.get("esa_rel_se"), 100 * d["esa_rel"]
    return f"{v if round(v, 2) != 0 else 0.0:+.2f} %" + (f" +/- {100 * se:.2f}" if isinstance(se, float) else "")


def _source(s: dict[str, Any]) -> str:
    src = s["source"]
    if src.get("kind") == "scene":
        return f"scene `{src['scene']}`, seed {src['seed']}"
    return f"{'SPEED+' if src.get('kind') == 'speed_plus' else 'SPEED'} `{src.get('root')}` `{src.get('split')}`"


def shift_markdown(r: dict[str, Any]) -> list[str]:
    """The shift tables of report.md (no lines for a report without shift sets): ESA +/- SE of every model on
    every set beside its in-domain ESA, each candidate's degradation against the baseline +/- paired SE, and G."""
    shift = r.get("shift") or {}
    if not shift:
        return []
    sets = list(shift)
    cands = list(r["candidates"])
    summ = r["shift_summary"]
    head = " | ".join(f"`{k}`" for k in sets)
    sep = "|---" * (len(sets) + 2)
    in_se = summ.get("in_domain_esa_se", {})
    lines = [
        "",
        "## Shifted sets (same models, same decoding; artifacts in onnxruntime, the baseline in torch)",
        "",
        "| set | source | images | what differs from training |",
        "|---|---|---|---|",
        *(f"| `{k}` | {_source(v)} | {v['baseline']['n_images']} | {v['description']} |" for k, v in shift.items()),
        "",
        "ESA +/- standard error of the mean over each set's images:",
        "",
        f"| model | in-domain | {head} | mean shifted |",
        sep + "|---|",
        f"| baseline (input model) | {_pm(r['baseline']['esa'], in_se.get('baseline'))} | "
        + " | ".join(_pm(shift[k]["baseline"]["esa"], shift[k]["baseline"]["esa_se"]) for k in sets)
        + f" | {summ['baseline']['mean_esa']:.4f} |",
    ]
    for c in cands:
        lines.append(
            f"| `{c}` | {_pm(r['candidates'][c]['metrics']['esa'], in_se.get('candidates', {}).get(c))} | "
            + " | ".join(_pm(shift[k]["candidates"][c]["esa"], shift[k]["candidates"][c]["esa_se"]) for k in sets)
            + f" | {summ['candidates'][c]['mean_esa']:.4f} |"
        )
    lines += [
        "",
        "ESA vs baseline (relative, +/- paired standard error over the set's images):",
        "",
        f"| candidate | in-domain | {head} | worst shifted |",
        sep + "|---|",
    ]
    for c in cands:
        sc = summ["candidates"][c]
        worst = {"esa_rel": sc["worst_esa_rel"], "esa_rel_se": sc["worst_esa_rel_se"]}
        lines.append(
            f"| `{c}` | {_pct(r['candidates'][c]['degradation'])} | "
            + " | ".join(_pct(shift[k]["candidates"][c]["degradation"]) for k in sets)
            + f" | {_pct(worst)} (`{sc['worst_set']}`) |"
        )
    lines += [
        "",
        "G = E_shift / E_in-domain of each model (+/- standard error; the paper's generalisation factor):",
        "",
        f"| model | {head} | mean G |",
        "|---" * (len(sets) + 2) + "|",
        "| baseline (input model) | "
        + " | ".join(_pm(shift[k]["g_factor"]["baseline"], shift[k]["g_factor_se"]["baseline"], ".2f") for k in sets)
        + f" | {summ['baseline']['mean_g']:.2f} |",
    ]
    for c in cands:
        lines.append(
            f"| `{c}` | "
            + " | ".join(
                _pm(shift[k]["g_factor"]["candidates"][c], shift[k]["g_factor_se"]["candidates"][c], ".2f")
                for k in sets
            )
            + f" | {summ['candidates'][c]['mean_g']:.2f} |"
        )
    fin = summ["candidates"].get(r.get("final"))
    if fin is not None:
        worst = {"esa_rel": fin["worst_esa_rel"], "esa_rel_se": fin["worst_esa_rel_se"]}
        lines += [
            "",
            f"**Final candidate `{r['final']}` on the shifted sets: worst `{fin['worst_set']}` {_pct(worst)} "
            f"relative to the baseline; mean shifted ESA {fin['mean_esa']:.4f}, mean G {fin['mean_g']:.2f}** "
            f"(baseline: {summ['baseline']['mean_esa']:.4f}, G {summ['baseline']['mean_g']:.2f}).",
        ]
    return lines


# ------------------------------------------------------------------------------------------------ reading


def _num(v: Any, path: Path, field: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise UserError(f"{path}: malformed report: '{field}' is not a finite number")
    return float(v)


def _same(path: Path, field: str, stated: Any, derived: float) -> None:
    got = _num(stated, path, field)
    if abs(got - derived) > 1e-9 + 1e-6 * abs(derived):
        raise UserError(
            f"{path}: field '{field}' ({got:.6g}) disagrees with the report's own ESA figures ({derived:.6g}): "
            "edited report?"
        )


def has_shift(rep: dict[str, Any]) -> bool:
    """Whether a report carries shifted-set figures (report v3 with at least one set)."""
    return rep.get("format_version") == SHIFT_VERSION and isinstance(rep.get("shift"), dict) and bool(rep["shift"])


def shift_figures(rep: dict[str, Any], path: Path, candidate: str) -> dict[str, Any]:
    """The figures the gate judges for ``candidate``, re-derived from the report's own per-set ESA figures:
    ``worst_set``, ``worst_esa_rel`` (largest relative degradation against the baseline over the sets),
    ``mean_g`` (mean over the sets of E_shift / E_in-domain). A stated degradation, G or summary that disagrees
    with the ESA figures is refused (exit 2), as for the in-domain degradation."""
    shift = rep["shift"]
    c_in = _num(rep["candidates"][candidate]["metrics"].get("esa"), path, f"candidates.{candidate}.metrics.esa")
    if c_in <= 0:
        raise UserError(f"{path}: malformed report: candidate {candidate!r}'s in-domain ESA {c_in} is not positive")
    rels: dict[str, float] = {}
    gs: list[float] = []
    for name, s in shift.items():
        where = f"shift.{name}"
        cands = s.get("candidates") if isinstance(s, dict) else None
        if (
            not isinstance(cands, dict)
            or not isinstance(s.get("baseline"), dict)
            or not isinstance(cands.get(candidate), dict)
        ):
            raise UserError(f"{path}: malformed report: '{where}' has no baseline or no candidate {candidate!r}")
        c = cands[candidate]
        b_esa = _num(s["baseline"].get("esa"), path, f"{where}.baseline.esa")
        c_esa = _num(c.get("esa"), path, f"{where}.candidates.{candidate}.esa")
        if b_esa <= 0:
            raise UserError(f"{path}: malformed report: '{where}.baseline.esa' ({b_esa}) is not positive")
        rels[name] = (c_esa - b_esa) / b_esa
        deg = c.get("degradation") if isinstance(c.get("degradation"), dict) else {}
        _same(path, f"{where}.candidates.{candidate}.degradation.esa_rel", deg.get("esa_rel"), rels[name])
        g = c_esa / c_in
        gf = s.get("g_factor") if isinstance(s.get("g_factor"), dict) else {}
        stated_g = gf.get("candidates", {}).get(candidate) if isinstance(gf.get("candidates"), dict) else None
        _same(path, f"{where}.g_factor.candidates.{candidate}", stated_g, g)
        gs.append(g)
    worst = max(rels, key=lambda k: rels[k])
    out = {"worst_set": worst, "worst_esa_rel": rels[worst], "mean_g": float(np.mean(gs)), "sets": list(rels)}
    summ = rep.get("shift_summary")
    sc = summ.get("candidates", {}).get(candidate) if isinstance(summ, dict) else None
    if not isinstance(sc, dict):
        raise UserError(f"{path}: malformed report: 'shift_summary.candidates.{candidate}' missing")
    _same(path, f"shift_summary.candidates.{candidate}.worst_esa_rel", sc.get("worst_esa_rel"), out["worst_esa_rel"])
    _same(path, f"shift_summary.candidates.{candidate}.mean_g", sc.get("mean_g"), out["mean_g"])
    return out


def shift_checks(rep: dict[str, Any], path: Path, candidate: str, limits: Any) -> list[dict[str, Any]]:
    """The gate's shift rows (``max_esa_rel_shift``, ``max_g_factor``), in the gate's check format. None for a
    report without shift sets and a budget that sets neither; a budget that sets one and a report without shift
    sets cannot be judged: one line, exit 2 (never a silent pass)."""
    asked = [f for f in ("max_esa_rel_shift", "max_g_factor") if getattr(limits, f, None) is not None]
    if not has_shift(rep):
        if asked:
            raise UserError(
                f"{path}: the report has no shift sets, and the budget sets {' and '.join(asked)}: re-run quantize "
                "with 'eval.shift' in the recipe (e.g. shift: eval-sets/shift-synthetic.yaml)"
            )
        return []
    f = shift_figures(rep, path, candidate)
    rows = []
    for cid, field, unit, value, desc in (
        ("esa_degradation_rel_shift", "max_esa_rel_shift", "ratio", f["worst_esa_rel"],
         f"worst shifted set's relative ESA degradation ({f['worst_set']}, of {len(f['sets'])} sets)"),
        ("g_factor", "max_g_factor", "factor", f["mean_g"],
         f"mean G = ESA shifted / in-domain over {len(f['sets'])} sets"),
    ):  # fmt: skip
        limit = getattr(limits, field, None)
        status = "skipped" if limit is None else ("pass" if value <= limit else "fail")
        rows.append(
            {
                "id": cid,
                "description": desc,
                "unit": unit,
                "value": float(value),
                "limit": None if limit is None else float(limit),
                "limit_spec": limit,
                "margin": None if limit is None else float(limit) - float(value),
                "status": status,
                "set": f["worst_set"] if cid == "esa_degradation_rel_shift" else None,
            }
        )
    return rows


def shift_lines(r: dict[str, Any]) -> list[str]:
    """One terminal line per model on the shifted sets (``quantize`` prints them under its candidates table)."""
    summ = r.get("shift_summary")
    if not summ:
        return []
    b = summ["baseline"]
    out = [f"shifted sets ({', '.join(summ['sets'])}): baseline mean ESA {b['mean_esa']:.4f}, mean G {b['mean_g']:.2f}"]
    for c, s in summ["candidates"].items():
        d = {"esa_rel": s["worst_esa_rel"], "esa_rel_se": s["worst_esa_rel_se"]}
        out.append(
            f"  {c}: mean ESA {s['mean_esa']:.4f}, mean G {s['mean_g']:.2f}, worst set {s['worst_set']} {_pct(d)}"
        )
    return out
