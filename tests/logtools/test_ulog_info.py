"""``logtools info`` on a ULog lists every topic in the file, with pyulog's message counts (not only the three topics
the dataset reads); a ULog holding two logs is reported."""

from __future__ import annotations

import re

import pytest

from logtools.pipeline import info, ingest_columns
from logtools.readers.ulog import TOPICS
from tests.logpaths import LARGE_ULOG, SHARED_FIXTURES, SMALL_ULOG, any_log


def pyulog_counts(path) -> dict[str, int]:
    """Messages per topic as pyulog counts them when it loads everything (``name[multi_id]`` past instance 0)."""
    from pyulog import ULog

    u = ULog(str(path), None, disable_str_exceptions=True)
    return {(d.name if d.multi_id == 0 else f"{d.name}[{d.multi_id}]"): len(d.data["timestamp"]) for d in u.data_list}


def manifest_counts(name: str) -> dict[str, int]:
    """The reference counts the shared fixture manifest lists for ``name`` (recorded when the fixtures were made)."""
    path = SHARED_FIXTURES / "MANIFEST.md"
    if not path.exists():
        pytest.skip(f"{path} not found (set HYBRID_UAV_FIXTURES to the shared fixture folder)")
    for line in path.read_text().splitlines():
        if line.startswith(f"- **{name}**"):
            body = line.split("): ", 1)[1]
            return {k: int(v) for k, v in re.findall(r"([\w\[\]]+):(\d+)", body)}
    pytest.skip(f"{name} has no count line in {path}")


@pytest.mark.parametrize("name", SMALL_ULOG + LARGE_ULOG)
def test_info_lists_every_topic_with_pyulogs_counts(name):
    p = any_log(name)
    d = info(p)
    want = pyulog_counts(p)
    assert d["message_counts"] == dict(sorted(want.items()))
    assert d["message_counts"] == manifest_counts(name)
    assert len(d["message_counts"]) > len(TOPICS)
    assert len(d["sessions"]) == 1 and not any("boot sessions" in w for w in d["warnings"])


def test_info_and_ingest_fill_the_same_channels():
    # info loads every topic, ingest only those it reads: the channels and their sources are the same.
    p = any_log("pyulog_sample_px4_events.ulg")
    d = info(p)
    _, meta = ingest_columns(p)
    assert set(d["channels"]) == set(meta["sources"])
    assert all(meta["sources"][k] == v for k, v in d["channels"].items())


def test_a_ulog_with_itself_is_listed_as_two_sessions(tmp_path):
    a = any_log("pyulog_sample_appended_multiple.ulg")
    twice = tmp_path / "twice.ulg"
    twice.write_bytes(a.read_bytes() * 2)
    d = info(twice)
    assert len(d["sessions"]) == 2 and d["notes"]["sessions"] == "2"
    assert d["message_counts"] == pyulog_counts(a)   # one copy's counts, not two
    assert sum(w.startswith("2 boot sessions in this log; the dataset holds session 1") for w in d["warnings"]) == 1
    s1, s2 = d["sessions"]
    assert (s1["start_s"], s1["end_s"]) == (s2["start_s"], s2["end_s"])
