"""``logtools view DATASET``: replay a canonical dataset into the companion's Rerun dashboard.

    logtools view DATASET.parquet [--rerun-save F.rrd | --rerun-connect [URL] | --rerun-spawn]

Every non-empty column goes through :meth:`infra.dashboard.Dashboard.log_columns` (one ``send_columns`` per
column) as the run ``log``, so a flight log and a SITL run share one blueprint: ``x_m y_m z_m`` become the
position (``/position/pn_m/log`` ...) and the 3-D trajectory, ``vx_m_s``... the velocity, ``batt_soc`` the SOC,
``gen_rpm`` the engine speed (:data:`DATASET_KEYS`); the other columns keep their names
(``/power/gen_power_w/log``, ``/voltage/batt_voltage_v/log``, ``/fuel/fuel_used_l/log``, ...). The time line is
``flight_time`` = the dataset's ``time_s`` (s since boot). An all-NaN column is left out.

Default is ``--rerun-spawn``; without a display that saves ``DATASET.rrd`` beside the dataset instead (one line on
stderr says so). Exit codes as DESIGN.md: 0 done, 2 bad input (one line on stderr naming the file, no output file).
"""

from __future__ import annotations

import argparse
import os
import sys

from infra.cli import UsageParser, parse_args_or_exit
from infra.errors import LogError

#: dataset column -> dashboard sample key, where the names differ (the rest are the same key).
DATASET_KEYS = {
    "x_m": "pos_n_m", "y_m": "pos_e_m", "z_m": "pos_d_m",
    "vx_m_s": "vn_m_s", "vy_m_s": "ve_m_s", "vz_m_s": "vd_m_s",
    "batt_soc": "soc", "gen_rpm": "engine_rpm",
}

RUN = "log"


def _load(dataset_path: str):
    import numpy as np

    from logtools.dataset import COLUMNS, read_parquet

    if not os.path.isfile(dataset_path):
        raise LogError(dataset_path, "no such file" if not os.path.exists(dataset_path) else "not a file")
    frame, meta = read_parquet(dataset_path)
    if "time_s" not in frame.columns:
        raise LogError(dataset_path, "not a canonical dataset (no time_s column)")
    known = [c for c in COLUMNS if c != "time_s" and c in frame.columns]
    if not known:
        raise LogError(dataset_path, "not a canonical dataset (none of the canonical data columns)")
    try:
        t = frame["time_s"].to_numpy(dtype=float)
        data = {DATASET_KEYS.get(c, c): frame[c].to_numpy(dtype=float) for c in known}
    except (TypeError, ValueError):
        raise LogError(dataset_path, "not a canonical dataset (non-numeric columns)") from None
    if not np.isfinite(t).any():
        raise LogError(dataset_path, "the dataset has no valid time_s")
    return t, data, meta


def view(dataset_path: str, mode: str | None = "spawn", target: str | None = None, run: str = RUN) -> str | None:
    """Replay ``dataset_path`` into a :class:`~infra.dashboard.Dashboard` (``mode``/``target`` as there).

    Returns the ``.rrd`` written (save, or spawn without a display), else the URL streamed to. Raises
    :class:`LogError` for bad input, before anything is written.
    """
    from infra.dashboard import Dashboard, DashboardError

    dataset_path = os.fspath(dataset_path)
    t, data, _ = _load(dataset_path)
    if mode == "spawn" and target is None:
        target = os.path.splitext(dataset_path)[0] + ".rrd"  # the fallback without a display
    if mode in ("save", "spawn") and target is not None:
        target = os.fspath(target)
        if not os.path.isdir(os.path.dirname(os.path.abspath(target))):
            raise LogError(target, "output folder does not exist")
    try:
        dash = Dashboard(mode, target)
    except DashboardError as e:
        raise LogError(None, str(e)) from None
    try:
        dash.log_columns(t, data, run=run)
    finally:
        dash.close()
    return dash.path or dash.url


def add_view_parser(subparsers) -> argparse.ArgumentParser:
    """The ``view`` sub-command on ``subparsers`` (from ``ArgumentParser.add_subparsers``); dispatch to view_cmd."""
    p = subparsers.add_parser("view", help="show a dataset in the Rerun dashboard (save, connect or spawn)",
                              description="Replay a canonical dataset into the hybrid-uav Rerun dashboard.")
    p.add_argument("dataset", metavar="DATASET.parquet")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--rerun-save", metavar="F.rrd", default=None, help="write a recording file")
    g.add_argument("--rerun-connect", metavar="URL", nargs="?", const="rerun+http://127.0.0.1:9876/proxy",
                   default=None, help="stream to a running viewer (default rerun+http://127.0.0.1:9876/proxy)")
    g.add_argument("--rerun-spawn", action="store_true",
                   help="start a viewer on 127.0.0.1 (the default; without a display: save DATASET.rrd beside it)")
    p.set_defaults(func=view_cmd)
    return p


def view_cmd(args) -> int:
    """Run ``logtools view`` from parsed ``args``: 0 done, 2 bad input (one line on stderr)."""
    if args.rerun_save:
        mode, target = "save", args.rerun_save
    elif args.rerun_connect:
        mode, target = "connect", args.rerun_connect
    else:
        mode, target = "spawn", None
    try:
        out = view(args.dataset, mode, target)
    except LogError as e:
        sys.stderr.write(f"logtools: {e.line()}\n")
        return 2
    print(f"{args.dataset} -> {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m logtools.view DATASET [...]`` (the same as ``logtools view``)."""
    p = UsageParser(prog="logtools")
    sub = p.add_subparsers(dest="command", parser_class=UsageParser)
    add_view_parser(sub)
    args = parse_args_or_exit(p, ["view", *(sys.argv[1:] if argv is None else argv)])
    return view_cmd(args)


if __name__ == "__main__":
    sys.exit(main())
