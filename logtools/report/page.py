"""The HTML page of ``logtools report``: the summary and the notes, the figures with their captions, and the tables
of the volatility, the identified parameters and the time scales.
"""

from __future__ import annotations

import html
import math

import numpy as np


def _fmt(v, spec=".4g"):
    if v is None:
        return "–"
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return format(v, spec) if isinstance(v, (int, float)) else html.escape(str(v))


def _rows(pairs):
    return "\n".join(f"<tr><th>{html.escape(str(k))}</th><td>{v}</td></tr>" for k, v in pairs)


def figure_html(stem, caption):
    return (f'<figure><img src="{stem}.png" alt="{html.escape(caption)}">'
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


_CSS = """body{font-family:system-ui,sans-serif;max-width:1060px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1.5em}th,td{border:1px solid #ccc;padding:3px 8px;text-align:left}
th{background:#f4f4f4}td.num{text-align:right;font-variant-numeric:tabular-nums}img{max-width:100%}
figure{margin:1em 0}figcaption{color:#555;font-size:0.9em}.bad{color:#b00}.good{color:#070}"""


def page_html(title, summary, skipped, notes, sections):
    parts = ["<!doctype html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>",
             f"<h1>{html.escape(title)}</h1>", "<h2>Summary</h2>", f"<table>{_rows(summary)}</table>"]
    if skipped:
        parts.append("<h2>Channels without data</h2><p>These columns are all NaN in this dataset, so they have no "
                     "plot:</p><ul>" + "".join(f"<li><code>{html.escape(c)}</code> ({html.escape(why)})</li>"
                                               for c, why in skipped) + "</ul>")
    if notes:
        parts.append("<h2>Notes</h2><ul>" + "".join(f"<li>{html.escape(n)}</li>" for n in notes) + "</ul>")
    parts.extend(sections)
    parts.append("</body></html>")
    return "\n".join(parts)


def params_section(res, ts, run, have):
    out = ["<h2>Identification</h2>",
           f"<p>Model: {html.escape(str(res.get('equations', res.get('model'))))}; "
           f"{_fmt(res.get('samples'), 'd')} samples, segment {html.escape(str(res.get('segment_s')))} s.</p>"]
    head = ("<tr><th>parameter</th><th>filter (EKF + RTS)</th><th>±2σ</th><th>output error</th><th>±2σ</th>"
            "<th>unit</th><th>agree?</th></tr>")
    dis = set(res.get("filter_vs_output_error_disagree") or [])
    rows = []
    for k, v in res["params"].items():
        if v.get("value") is None:
            rows.append(f"<tr><td>{html.escape(k)}</td><td colspan=4>not identifiable, fixed to "
                        f"{_fmt(v.get('fixed_to'))}</td><td>{html.escape(str(v.get('unit')))}</td><td></td></tr>")
            continue
        two = lambda s: None if s is None else 2 * s  # noqa: E731
        flag = '<span class="bad">disagree</span>' if k in dis else "yes"
        rows.append(f"<tr><td>{html.escape(k)}</td><td class=num>{_fmt(v['value'])}</td>"
                    f"<td class=num>{_fmt(two(v.get('std')), '.2g')}</td>"
                    f"<td class=num>{_fmt(v.get('value_output_error'))}</td>"
                    f"<td class=num>{_fmt(two(v.get('std_output_error')), '.2g')}</td>"
                    f"<td>{html.escape(str(v.get('unit')))}</td><td>{flag}</td></tr>")
    out.append(f"<table>{head}{''.join(rows)}</table>")
    if dis:
        out.append("<p class=bad>The filter and the output-error fit disagree (by more than 3 combined σ) on: "
                   + ", ".join(f"<b>{html.escape(k)}</b>" for k in sorted(dis))
                   + ". Treat these values with care: the model may be missing an effect the two estimators "
                     "absorb differently.</p>")
    else:
        out.append("<p>The filter and the output-error fit agree on every parameter (within 3 combined σ).</p>")
    if "params" in have:
        out.append(figure_html("params", "Parameters relative to the filter estimate, with 2σ bands."))
    if "fit" in have and run is not None:
        t, meas, sim = run
        rms = np.sqrt(np.nanmean((sim - meas) ** 2, axis=0))
        cells = "".join(f"<td class=num>{_fmt(float(r), '.3g')}</td>" for r in rms)
        out.append(figure_html("fit", "Open-loop simulation of the identified model on the log's inputs (dashed) against "
                               "the measured states. Position drifts by construction: it integrates velocity error."))
        out.append("<table><tr><th></th><th>x m</th><th>y m</th><th>v_x m/s</th><th>v_y m/s</th><th>fuel</th></tr>"
                   f"<tr><th>rms(model − measured)</th>{cells}</tr></table>")
    if ts is not None:
        cls = "good" if ts["verdict"] == "justified" else "bad"
        out.append(f"<h2>Time scales</h2><p class={cls}>{html.escape(ts['summary'])}</p>")
        rows = "".join(f"<tr><td>{html.escape(e['mode'])}</td><td class=num>{_fmt(e['re'], '.4g')}</td>"
                       f"<td class=num>{_fmt(e['time_constant_s'])}</td></tr>" for e in ts["eigenvalues"])
        out.append("<table><tr><th>mode</th><th>Re λ (1/s)</th><th>time constant (s)</th></tr>" + rows + "</table>")
        out.append("<table>" + _rows([
            ("T_slow x, y (s)", f"{_fmt(ts['t_slow_s']['x'])}, {_fmt(ts['t_slow_s']['y'])} "
                                f"(from {html.escape(ts['t_slow_source'])})"),
            ("position time scale x, y (s)", f"{_fmt(ts['t_position_s']['x'])}, {_fmt(ts['t_position_s']['y'])}"),
            ("ε_x, ε_y", f"{_fmt(ts['epsilon']['x'], '.3g')}, {_fmt(ts['epsilon']['y'], '.3g')}"),
            ("verdict", f"{html.escape(ts['verdict'])} (threshold ε < {ts['threshold']:g})")]) + "</table>")
        if "timescales" in have:
            out.append(figure_html("timescales", "Time constants of the linearised model and ε against the threshold."))
    return "\n".join(out)


def volatility_section(vol, have, span):
    if "volatility" not in have:
        return ""
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td class=num>{_fmt(v['per_sample'], '.3g')}</td>"
                   f"<td class=num>{_fmt(v['per_s'], '.3g')}</td><td class=num>"
                   f"{_fmt(v['centred_std_per_sample'], '.3g')}</td><td class=num>{_fmt(v['relative_per_s'], '.3g')}"
                   f"</td><td>{html.escape(v['unit'])}</td></tr>" for k, v in vol.items() if v["pairs"])
    return ("<h2>Volatility</h2><p>Size of the sample-to-sample changes of each model state (thesis §4.1): the rms "
            "of the first differences, per sample and per second, the centred standard deviation the thesis "
            "prints, and the per-second figure over the state's own spread (unit-free, comparable across states)"
            f", over {html.escape(span)}.</p><table><tr><th>state</th><th>per sample</th><th>per s</th>"
            f"<th>centred std</th><th>relative (1/s)</th><th>unit</th></tr>{rows}</table>" + figure_html("volatility", "Volatility of the model states."))
