"""``logtools report`` from start to end: the inputs checked (a canonical dataset, a thesis ``params.json``), the
figures (:mod:`logtools.report.figures`) and the page (:mod:`logtools.report.page`) written into a temporary
folder, and that folder put in place of the output whole (:func:`render_report`).
"""

from __future__ import annotations

import html
import json
import os
import shutil
import sys
import time

import numpy as np

from infra.errors import LogError
from infra.files import new_temp_dir, sync_folder_of, sync_path
from logtools.report.figures import (TIME_FIGURES, fit_figure, has_data, params_figure, simulate_open_loop,
                                     time_figure, timescale_figure, trajectory_figure, volatility_figure)
from logtools.report.page import figure_html, page_html, params_section, volatility_section


class Progress:
    """A progress bar on a terminal, plain lines otherwise (a log file or a pipe gets no carriage returns).

    Parameters
    ----------
    total : number of steps.
    label : what is in progress, printed first.
    stream : where to write (default sys.stderr, so stdout stays clean for output a script may parse).
    enabled : False writes nothing.
    """

    def __init__(self, total: int, label: str = "report", stream=None, enabled: bool = True):
        self.total = max(int(total), 1)
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())
        self.done_steps = 0
        self._t0 = time.monotonic()

    def step(self, what: str) -> None:
        """Record that the step named ``what`` is starting."""
        self.done_steps = min(self.done_steps + 1, self.total)
        if not self.enabled:
            return
        k, n = self.done_steps, self.total
        if self.tty:
            width = 24
            fill = int(round(width * (k - 1) / n))
            bar = "#" * fill + "-" * (width - fill)
            self.stream.write(f"\r{self.label} [{bar}] {k}/{n} {what:<24.24}")
        else:
            self.stream.write(f"{self.label}: {k}/{n} {what}\n")
        self.stream.flush()

    def close(self) -> None:
        """Finish the bar (a full bar and a newline on a terminal, one closing line otherwise)."""
        if not self.enabled:
            return
        dt = time.monotonic() - self._t0
        if self.tty:
            self.stream.write(f"\r{self.label} [{'#' * 24}] {self.total}/{self.total} done in {dt:.1f} s"
                              + " " * 12 + "\n")
        else:
            self.stream.write(f"{self.label}: done in {dt:.1f} s\n")
        self.stream.flush()


def _load_dataset(path):
    from logtools.dataset import COLUMNS, DATA_COLUMNS, read_parquet

    if not os.path.isfile(path):
        raise LogError(path, "no such file")
    df, meta = read_parquet(path)
    if "time_s" not in df.columns:
        raise LogError(path, "not a hybrid-uav dataset (no time_s column; write one with logtools ingest)")
    known = [c for c in DATA_COLUMNS if c in df.columns]
    if not known:
        raise LogError(path, "not a hybrid-uav dataset (none of the canonical columns)")
    if len(df) < 2:
        raise LogError(path, f"the dataset has {len(df)} rows; a report needs at least 2")
    notes = []
    absent = [c for c in DATA_COLUMNS if c not in df.columns]
    if absent:
        notes.append("columns not in the file (treated as no data): " + ", ".join(absent))
        for c in absent:
            df[c] = np.nan
    t = df["time_s"].to_numpy(np.float64)
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise LogError(path, "time_s is not finite and strictly increasing: not a canonical dataset")
    return df[list(COLUMNS)], meta, notes


def _load_params(path):
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise LogError(path, "no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise LogError(path, f"cannot read ({type(e).__name__})") from None
    try:
        res = json.loads(text)
    except json.JSONDecodeError as e:
        raise LogError(path, f"not JSON (line {e.lineno}): not a params.json from logtools identify") from None
    table = res.get("params") if isinstance(res, dict) else None
    if not isinstance(table, dict) or not table or not all(
            isinstance(v, dict) and "value" in v and "unit" in v for v in table.values()):
        raise LogError(path, "not a params.json from logtools identify (no table of parameters with value and unit)")
    model = res.get("model")
    if model != "thesis":
        raise LogError(path, f"parameters of model {model!r}: the report can simulate only the 'thesis' model")
    return res


def _segment(df, res):
    """The rows of the span the parameters were identified on (identify's ``segment_s``), else all of them: the
    time-scale analysis then describes the same data as the parameters (as identify's own result does)."""
    seg = res.get("segment_s")
    if not (isinstance(seg, (list, tuple)) and len(seg) == 2 and all(isinstance(s, (int, float)) for s in seg)):
        return df
    t = df["time_s"].to_numpy(np.float64)
    sel = (t >= seg[0] - 1e-9) & (t <= seg[1] + 1e-9)
    return df[sel] if sel.sum() >= 2 else df



def _prepare_out_dir(dataset_path, out_dir):
    if out_dir is None:
        stem = os.path.splitext(os.path.abspath(dataset_path))[0]
        out_dir = stem + "_report"
    out_dir = os.path.abspath(out_dir)
    parent = os.path.dirname(out_dir)
    if not os.path.isdir(parent):
        raise LogError(out_dir, "output folder's parent does not exist")
    if os.path.exists(out_dir):
        if not os.path.isdir(out_dir):
            raise LogError(out_dir, "exists and is not a folder")
        # Only an empty folder or an earlier report is replaced: never a folder holding someone's other files.
        entries = os.listdir(out_dir)
        if entries and "report.html" not in entries:
            raise LogError(out_dir, "exists and is not a report folder (no report.html); choose another output")
    return out_dir, parent


def _install(tmp, out_dir, parent):
    """Move the finished folder into place; an earlier report there is replaced only once the new one is whole."""
    old = None
    if os.path.exists(out_dir):
        old = new_temp_dir(parent, prefix=".old-report-")
        os.rmdir(old)
        os.rename(out_dir, old)
    try:
        sync_path(tmp)  # the figures on disk before the name points at them
        os.rename(tmp, out_dir)
        sync_folder_of(out_dir)
    except BaseException:
        if old is not None:
            os.rename(old, out_dir)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def render_report(dataset_path, params_path=None, out_dir=None, progress=True) -> dict:
    """Render the figures of a dataset (and of its identified model) as PNG files and a ``report.html``.

    Parameters
    ----------
    dataset_path : a canonical dataset (``logtools ingest``'s Parquet file).
    params_path : optional ``params.json`` of ``logtools identify`` (thesis model) for the identification, fit and
        time-scale figures.
    out_dir : the folder to write (default: the dataset's path without suffix plus ``_report``). Replaced if it
        holds an earlier report; refused if it holds anything else.
    progress : show progress on stderr (a bar on a terminal, plain lines otherwise).

    Returns
    -------
    dict with ``out_dir``, ``html`` (the page's path), ``figures`` ({stem: PNG path}), ``skipped_channels``
    ([(column, reason)]), ``notes`` and, with params, ``timescale`` (the :func:`logtools.timescale.timescale_analysis`
    result).

    Raises
    ------
    LogError : the dataset is not one (not Parquet, no time_s, no canonical column), the params file is not ours,
        or the output folder cannot be used. One line, naming the file.
    """
    from logtools.dataset import DATA_COLUMNS
    from logtools.timescale import state_volatility, timescale_analysis

    df, meta, notes = _load_dataset(dataset_path)
    res = _load_params(params_path) if params_path is not None else None
    out_dir, parent = _prepare_out_dir(dataset_path, out_dir)

    ts = None
    if res is not None:
        try:
            ts = timescale_analysis(_segment(df, res), res, model=res["model"])
        except LogError as e:
            raise LogError(params_path, e.problem) from None
    skipped = [(c, "no data in this log") for c in DATA_COLUMNS if not has_data(df, c)]

    steps = 1 + len(TIME_FIGURES) + 1 + (3 if res is not None else 0) + 1
    bar = Progress(steps, label="report", enabled=progress)
    tmp = new_temp_dir(parent, prefix=".tmp-report-")  # the user's folder mode, as for any folder they make
    try:
        have = {}
        bar.step("trajectory")
        p = trajectory_figure(df, tmp)
        if p:
            have["trajectory"] = p
        captions = {"trajectory": "Horizontal track (north up) and altitude."}
        for stem, title, panels in TIME_FIGURES:
            bar.step(stem)
            p = time_figure(df, title, panels, tmp, stem)
            if p:
                have[stem] = p
                captions[stem] = title + "."
            else:
                notes.append(f"no {stem} figure: none of its channels has data")
        bar.step("volatility")
        vol = ts["volatility"] if ts is not None else state_volatility(df)
        p = volatility_figure(vol, tmp)
        if p:
            have["volatility"] = p
        run = None
        if res is not None:
            bar.step("parameters")
            p = params_figure(res, tmp)
            if p:
                have["params"] = p
            bar.step("open-loop fit")
            run = simulate_open_loop(df, res)
            if run is not None:
                have["fit"] = fit_figure(run, tmp)
            else:
                notes.append("no fit figure: the log has no stretch where the force inputs fx_n, fy_n, "
                             "batt_power_w and the five states are all measured")
            bar.step("time scales")
            p = timescale_figure(ts, tmp)
            if p:
                have["timescales"] = p
        bar.step("page")
        t = df["time_s"].to_numpy(np.float64)
        with_data = len(DATA_COLUMNS) - len(skipped)
        summary = [
            ("dataset", html.escape(os.path.basename(dataset_path))),
            ("source log", html.escape(str(meta.get("source_file") or meta.get("source") or "–"))),
            ("vendor / vehicle / firmware", html.escape(" / ".join(str(meta.get(k) or "–")
                                                                for k in ("vendor", "vehicle", "firmware")))),
            ("time since boot (s)", f"{t[0]:.1f} – {t[-1]:.1f}"),
            ("duration", f"{t[-1] - t[0]:.1f} s ({(t[-1] - t[0]) / 60:.1f} min)"),
            ("samples", f"{len(df)} at {1.0 / float(np.median(np.diff(t))):.3g} Hz"),
            ("channels with data", f"{with_data} of {len(DATA_COLUMNS)}"),
        ]
        if res is not None:
            summary.append(("parameters", html.escape(os.path.basename(params_path))))
            summary.append(("time-scale verdict", html.escape(ts["verdict"])))
        sections = []
        for stem in ["trajectory"] + [s for s, _, _ in TIME_FIGURES]:
            if stem in have:
                sections.append(f"<h2>{html.escape(stem.capitalize())}</h2>" + figure_html(stem, captions[stem]))
        span = ("the identified segment " + str(res.get("segment_s")) + " s"
                if res is not None and res.get("segment_s") else "the whole log")
        sections.append(volatility_section(vol, have, span))
        if res is not None:
            sections.append(params_section(res, ts, run, have))
        title = f"Flight report: {os.path.basename(dataset_path)}"
        page = page_html(title, summary, skipped, notes, sections)
        with open(os.path.join(tmp, "report.html"), "w", encoding="utf-8") as f:
            f.write(page)
        _install(tmp, out_dir, parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    bar.close()
    figures = {k: os.path.join(out_dir, os.path.basename(v)) for k, v in have.items()}
    out = {"out_dir": out_dir, "html": os.path.join(out_dir, "report.html"), "figures": figures,
           "skipped_channels": skipped, "notes": notes}
    if ts is not None:
        out["timescale"] = ts
    return out
