"""Integrity: damage is named as damage, a cut-off file is a bit-exact prefix, and a study
writes the same tables fresh, resumed and re-run.

* MCAP logs (:mod:`tfvs_cli.logs.reader`): a whole record that fails a check (chunk CRC,
  data-section CRC, summary CRC, summary statistics and indexes) raises ``LogFormatError``
  with ``"damaged"``; a file cut at any byte reads as a prefix with ``truncated=True``.
* Datasets (:func:`tfvs_cli.pipeline.record.load_dataset`): MCAP metadata records carry no
  CRC, so the stored ``config_hash`` is what vouches for the config a dataset holds.
* Studies: ``runs.csv`` has the same columns fresh and resumed; ``table.csv`` and
  ``table.md`` hold no wall-clock time (that is ``timing.csv``) and are byte-identical
  between two executions of the same study.
"""

from __future__ import annotations

import json
import struct
import zlib
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from mcap.writer import Writer

from tfvs_cli.config.scenario import load_config
from tfvs_cli.config.study import validate_study
from tfvs_cli.logs import LogFormatError, LogWriter, iter_log, read_log, repair_log
from tfvs_cli.pipeline.record import load_dataset, record_dataset
from tfvs_cli.reports.study import run_and_report
from tfvs_cli.reports.tables import _fmt
from tfvs_cli.studies.store import PROVENANCE_FIELDS, RUNS_JSONL, read_records

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / "configs" / "scenarios" / "general_motion.yaml"
MAGIC = b"\x89MCAP0\r\n"
OP_CHUNK, OP_DATA_END, OP_STATISTICS, OP_FOOTER = 0x06, 0x0F, 0x0B, 0x02
T0 = 1_700_000_000_000_000_000


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    """Study outputs are relative to the working directory: a tmp one here."""
    monkeypatch.chdir(tmp_path)


# --------------------------------------------------------------------------- MCAP helpers


def records(data: bytes) -> list[tuple[int, int, int]]:
    """``(offset, opcode, record length)`` of every top-level record, parsed independently
    of the reader under test (opcode byte + little-endian uint64 length)."""
    out, pos = [], len(MAGIC)
    while pos + 9 <= len(data) - len(MAGIC):
        op, n = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, 9 + n))
        pos += 9 + n
    return out


def chunk_payload(data: bytes, offset: int) -> tuple[int, int]:
    """Byte range of a chunk's (compressed) records: after start/end time, uncompressed size,
    CRC, compression string and records length."""
    p = offset + 9 + 8 + 8 + 8 + 4
    (n_comp,) = struct.unpack_from("<I", data, p)
    p += 4 + n_comp
    (n_rec,) = struct.unpack_from("<Q", data, p)
    return p + 8, p + 8 + n_rec


def without_data_crc(data: bytes) -> bytes:
    """The file with its DataEnd CRC set to 0 ("not computed"), to isolate another check."""
    end = next(o for o, op, _ in records(data) if op == OP_DATA_END)
    return data[: end + 9] + b"\0\0\0\0" + data[end + 13 :]


def flip(data: bytes, i: int, bit: int = 0) -> bytes:
    b = bytearray(data)
    b[i] ^= 1 << bit
    return bytes(b)


def write_log(path, compression="zstd") -> list[dict]:
    """A run log with one chunk per message (flush_interval_s=0), JSON and protobuf topics."""
    payloads = []
    with LogWriter(path, kind="run", flush_interval_s=0, compression=compression) as w:
        w.write_metadata("config", {"json": json.dumps({"fx": 500.0, "fy": 500.0})})
        for i in range(10):
            p = {"i": i, "x": np.random.default_rng(i).normal(size=4)}
            payloads.append(p)
            w.write_json("/a", "tfvs.A", p, T0 + i)
            if i % 3 == 0:
                w.write_raw_image("/img", "camera", np.full((4, 6), i, np.uint8), T0 + i)
    return payloads


def all_messages(log) -> dict:
    return {t: log.messages(t) for t in log.topics}


def assert_damaged(path, *needles):
    """read_log, iter_log and repair_log all refuse ``path`` as damaged, never truncated."""
    with pytest.raises(LogFormatError) as exc:
        read_log(path)
    msg = str(exc.value)
    assert "damaged" in msg and str(path) in msg, msg
    assert "truncat" not in msg and "interrupt" not in msg, msg
    assert "\n" not in msg
    for n in needles:
        assert n in msg, msg
    with pytest.raises(LogFormatError, match="damaged"):
        list(iter_log(path))
    out = Path(path).with_name("repaired.mcap")
    with pytest.raises(LogFormatError, match="damaged"):
        repair_log(path, out)
    assert not out.exists()  # a damaged file is never rewritten into a clean-looking one
    return msg


# ------------------------------------------------------------------- 1. damage vs truncation


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_bit_flip_in_a_chunk_payload_is_damage(tmp_path, compression):
    path = tmp_path / "run.mcap"
    write_log(path, compression)
    data = path.read_bytes()
    chunks = [off for off, op, _ in records(data) if op == OP_CHUNK]
    assert len(chunks) == 14  # 10 + 4 messages, one chunk each
    bad = tmp_path / "bad.mcap"
    for off in (chunks[0], chunks[5], chunks[-1]):
        start, end = chunk_payload(data, off)
        for i in (start, (start + end) // 2, end - 1):
            bad.write_bytes(flip(data, i, bit=i % 8))
            msg = assert_damaged(bad, f"chunk at byte {off}")
            if compression == "none":  # the records themselves changed: only the CRC tells
                assert "fails its CRC" in msg
            else:
                assert "fails its CRC" in msg or "cannot be decompressed" in msg


def test_every_single_bit_flip_in_a_chunk_record_is_caught(tmp_path):
    """Any one flipped bit of a chunk record (header fields included) raises 'damaged', or
    leaves every decoded byte unchanged (a zstd frame-header bit that carries nothing)."""
    path = tmp_path / "run.mcap"
    write_log(path, "none")
    data = path.read_bytes()
    ref = all_messages(read_log(path))
    off, _, n = [r for r in records(data) if r[1] == OP_CHUNK][3]
    bad = tmp_path / "bad.mcap"
    for i in range(off, off + n):
        bad.write_bytes(flip(data, i, bit=(i * 5) % 8))
        try:
            log = read_log(bad)
        except LogFormatError as exc:
            assert "damaged" in str(exc), (i, str(exc))
        else:
            pytest.fail(f"flipping byte {i - off} of the chunk at {off} went unnoticed: "
                        f"same messages: {all_messages(log) == ref}")


def test_crc_mismatch_names_the_chunk_offset_and_both_crcs(tmp_path):
    path = tmp_path / "run.mcap"
    write_log(path, "none")
    data = path.read_bytes()
    off = [o for o, op, _ in records(data) if op == OP_CHUNK][2]
    start, _ = chunk_payload(data, off)
    (path.parent / "bad.mcap").write_bytes(flip(data, start + 30, 3))
    msg = assert_damaged(path.parent / "bad.mcap", f"chunk at byte {off} fails its CRC",
                         "stored 0x", "computed 0x")
    assert msg.startswith(f"{path.parent / 'bad.mcap'}: damaged: chunk at byte {off}")


def test_a_hidden_chunk_disagrees_with_the_summary(tmp_path):
    """A chunk's opcode altered (0x06 -> 0x07, a message index) hides its messages from a
    forward reader; the summary's statistics and chunk index expose it."""
    path = tmp_path / "run.mcap"
    write_log(path)
    data = without_data_crc(path.read_bytes())  # else the data-section CRC tells first
    off = [o for o, op, _ in records(data) if op == OP_CHUNK][4]
    path.write_bytes(flip(data, off, 0))
    assert_damaged(path, "the data section holds 13 messages where its summary counts 14",
                   "chunk index")


def test_a_stretched_record_length_is_damage_not_truncation(tmp_path):
    """A length field altered so that the record runs past the end: in a file that ends in
    its closing magic this is damage (a cut-off file has no closing magic)."""
    path = tmp_path / "run.mcap"
    write_log(path)
    data = path.read_bytes()
    off = [o for o, op, _ in records(data) if op == OP_CHUNK][4]
    path.write_bytes(flip(data, off + 1 + 6, 0))  # + 2**48 bytes
    assert_damaged(path, f"record (opcode 0x06) at byte {off} cut off", "closing magic")


def test_summary_footer_and_closing_magic_damage(tmp_path):
    path = tmp_path / "run.mcap"
    write_log(path)
    data = path.read_bytes()
    recs = records(data)
    stats = next(o for o, op, _ in recs if op == OP_STATISTICS)
    footer = next(o for o, op, _ in recs if op == OP_FOOTER)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(flip(data, stats + 9, 0))  # message_count in the statistics
    assert_damaged(bad, "summary section", "fails its CRC")
    bad.write_bytes(flip(data, footer + 9 + 16, 0))  # the footer's summary CRC
    assert_damaged(bad, "summary section", "fails its CRC")
    bad.write_bytes(flip(data, len(data) - 3, 0))
    assert_damaged(bad, "closing magic")
    bad.write_bytes(data + b"\0" * 5)
    assert_damaged(bad, "5 bytes follow the closing magic")


def _tfvs_mcap(path, *, data_crcs: bool) -> None:
    """A tfvs log written with mcap's own writer, with or without the data-section CRC."""
    with open(path, "wb") as f:
        w = Writer(f, enable_data_crcs=data_crcs)
        w.start(profile="tfvs", library="test")
        w.add_metadata("tfvs", {"format_version": "1", "kind": "dataset"})
        w.add_metadata("config", {"json": json.dumps({"fx": 500.0, "fy": 500.0})})
        sid = w.register_schema("tfvs.A", "jsonschema", b"{}")
        cid = w.register_channel("/a", "json", sid)
        for i in range(3):
            w.add_message(cid, log_time=i, data=json.dumps({"i": i}).encode(), publish_time=i)
        w.finish()


def test_metadata_damage_is_caught_only_by_the_data_section_crc(tmp_path):
    """MCAP metadata records have no CRC of their own: a changed value of the same length
    ("fx": 500.0 -> 501.0) is only caught by the DataEnd CRC of the whole data section, which
    mcap's Python writer computes with ``enable_data_crcs=True`` only."""
    for crcs in (True, False):
        path = tmp_path / f"crc_{crcs}.mcap"
        _tfvs_mcap(path, data_crcs=crcs)
        data = path.read_bytes()
        assert data.count(b'"fx": 500.0') == 1
        path.write_bytes(data.replace(b'"fx": 500.0', b'"fx": 501.0'))
        if crcs:
            assert_damaged(path, "data section fails its CRC")
        else:  # nothing in the file can tell: the altered value is read back
            log = read_log(path)
            assert json.loads(log.metadata["config"]["json"])["fx"] == 501.0
            assert not log.truncated


def test_logwriter_files_carry_a_data_section_crc(tmp_path):
    """PENDING an edit of tfvs_cli/logs/writer.py (not this module's owner): LogWriter should
    pass ``enable_data_crcs=True`` to mcap's Writer, so that damage to metadata records (the
    config, provenance, views of a dataset) is caught on read."""
    path = tmp_path / "run.mcap"
    write_log(path)
    data = path.read_bytes()
    off = next(o for o, op, _ in records(data) if op == OP_DATA_END)
    (stored,) = struct.unpack_from("<I", data, off + 9)
    assert stored == zlib.crc32(data[:off]), (
        "LogWriter writes no data-section CRC: in tfvs_cli/logs/writer.py, construct "
        "mcap's Writer(..., enable_data_crcs=True)")
    path.write_bytes(data.replace(b'"fx": 500.0', b'"fx": 501.0'))
    assert_damaged(path, "data section fails its CRC")


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_a_file_cut_anywhere_is_a_bit_exact_prefix(tmp_path, compression):
    path = tmp_path / "run.mcap"
    payloads = write_log(path, compression)
    data = path.read_bytes()
    full = read_log(path)
    assert not full.truncated
    recs = records(data)
    chunk_ends = [o + n for o, op, n in recs if op == OP_CHUNK]
    first_chunk = min(o for o, op, _ in recs if op == OP_CHUNK)
    cuts = {first_chunk, first_chunk + 1, len(data) - 1, len(data) - len(MAGIC)}
    for e in chunk_ends:
        cuts |= {e - 1, e, e + 1, e + 20}
    cuts |= set(np.random.default_rng(0).integers(first_chunk, len(data), 60).tolist())
    cut = tmp_path / "cut.mcap"
    ref = full.messages("/a")
    for n in sorted(cuts):
        cut.write_bytes(data[:n])
        log = read_log(cut)  # no exception: a cut-off file is not damaged
        assert log.truncated, n
        assert log.problem and "damaged" not in log.problem
        assert log.n_messages == sum(e <= n for e in chunk_ends), n
        msgs = log.messages("/a") if "/a" in log.channels else []
        assert msgs == ref[: len(msgs)], n
        for (_, m), p in zip(msgs, payloads, strict=False):
            np.testing.assert_array_equal(np.asarray(m["x"]).view(np.uint64),
                                          p["x"].view(np.uint64))
        assert len(list(iter_log(cut))) == log.n_messages


# ------------------------------------------------------------ 2. the dataset's config hash


def test_a_dataset_whose_config_was_altered_is_damaged(tmp_path):
    """load_dataset compares ``provenance["config_hash"]`` with the hash of the config it
    read back: the one guard of the config, since MCAP metadata records have no CRC."""
    path = record_dataset(load_config(SCENARIO), tmp_path / "ds.mcap")
    ds = load_dataset(path)  # intact: loads
    assert ds.cfg.camera.fx == 500.0
    data = path.read_bytes()
    assert data.count(b'"fx": 500.0') == 1  # the config metadata record (not compressed)
    altered = bytearray(data.replace(b'"fx": 500.0', b'"fx": 501.0'))
    # If the writer stores a data-section CRC, recompute it, so that this test exercises
    # the config hash (metadata records have no CRC of their own in MCAP).
    end = next(o for o, op, _ in records(bytes(altered)) if op == OP_DATA_END)
    if struct.unpack_from("<I", altered, end + 9)[0]:
        struct.pack_into("<I", altered, end + 9, zlib.crc32(bytes(altered[:end])))
    path.write_bytes(bytes(altered))
    assert json.loads(read_log(path).metadata["config"]["json"])["camera"]["fx"] == 501.0
    try:
        ds = load_dataset(path)
    except LogFormatError as exc:
        msg = str(exc)
        assert msg.startswith(f"{path}: damaged: the stored config"), msg
        assert "hash" in msg and "does not match" in msg, msg
    else:
        pytest.fail("load_dataset accepted a dataset whose config no longer matches its "
                    f"provenance config_hash (fx read back as {ds.cfg.camera.fx}): wire the "
                    "config-hash check into tfvs_cli/pipeline/record.py::load_dataset")


# ------------------------------------------------------------------------------ 3, 4. studies


def tiny(**extra) -> dict:
    """2 methods x 2 seeds x 30 frames with pixel noise, serial, no figures."""
    d = {
        "name": "tiny",
        "scenarios": [str(SCENARIO)],
        "overrides": {"stop.max_iterations": 30, "stop.error_tol": 0.0},
        "methods": ["proposed", "ibvs"],
        "perturbation": {"type": "pixel_noise", "sigma_px": [0.5]},
        "seeds": 2,
        "output": "reports/tiny",
        "executor": {"type": "serial"},
        "figures": {"enabled": False},
    }
    d.update(extra)
    return d


def test_runs_csv_has_the_same_columns_fresh_and_resumed():
    d = tiny()
    fresh = run_and_report(validate_study(d, "s.yaml"))
    out = fresh.output
    assert fresh.ran == 4
    a = pd.read_csv(out / "runs.csv")
    table_a = (out / "table.csv").read_bytes()
    # every run resumed from runs.jsonl
    resumed = run_and_report(validate_study(d, "s.yaml"))
    assert (resumed.skipped, resumed.ran) == (4, 0)
    b = pd.read_csv(out / "runs.csv")
    assert list(b.columns) == list(a.columns), (
        f"resumed runs.csv gained {sorted(set(b.columns) - set(a.columns))}, lost "
        f"{sorted(set(a.columns) - set(b.columns))}, or reordered its columns")
    assert not set(PROVENANCE_FIELDS) & set(b.columns)
    pd.testing.assert_frame_equal(a, b, check_exact=True)  # the stored wall_s too
    assert (out / "table.csv").read_bytes() == table_a
    # partly resumed: two runs stored, a torn third line, two run again
    jl = out / RUNS_JSONL
    lines = jl.read_text().splitlines()
    jl.write_text("\n".join(lines[:2]) + "\n" + lines[2][:50])
    partial = run_and_report(validate_study(d, "s.yaml"))
    assert (partial.skipped, partial.ran) == (2, 2)
    c = pd.read_csv(out / "runs.csv")
    assert list(c.columns) == list(a.columns)
    assert "wall_s" in c.columns
    pd.testing.assert_frame_equal(a.drop(columns="wall_s"), c.drop(columns="wall_s"),
                                  check_exact=True)
    assert (out / "table.csv").read_bytes() == table_a
    # runs.jsonl keeps the provenance; read_records hands back the row alone
    for line in jl.read_text().splitlines():
        if line.strip().endswith("}"):
            assert set(PROVENANCE_FIELDS) <= set(json.loads(line))
    rows = read_records(jl)
    assert rows and all(not set(PROVENANCE_FIELDS) & set(r) for r in rows.values())
    full = read_records(jl, provenance=True)
    assert all(r["config"]["seed"] == r["seed"] for r in full.values())


def test_tables_are_byte_identical_between_two_fresh_runs():
    st = validate_study(tiny(), "s.yaml")
    first = run_and_report(st)
    out = first.output
    files = {name: (out / name).read_bytes() for name in ("table.csv", "table.md")}
    timing_1 = pd.read_csv(out / "timing.csv")
    again = run_and_report(st, fresh=True)
    assert again.ran == 4  # really re-run: new wall times
    for name, before in files.items():
        assert (out / name).read_bytes() == before, f"{name} differs between two runs"
    table = pd.read_csv(out / "table.csv")
    assert not [c for c in table.columns if c.startswith("wall_s")]
    md_tables = [line for line in (out / "table.md").read_text().splitlines()
                 if line.startswith("|")]
    assert md_tables and not [line for line in md_tables if "wall" in line]
    assert "wall_s" in pd.read_csv(out / "runs.csv").columns  # per run, as documented
    timing = pd.read_csv(out / "timing.csv")
    assert list(timing.columns) == ["scenario", "method", "sigma_px", "n", "n_timed",
                                    "wall_s_mean", "wall_s_median", "wall_s_sum"]
    assert list(timing["n"]) == [2, 2] and list(timing["n_timed"]) == [2, 2]
    assert (timing["wall_s_sum"] > 0).all()
    runs = pd.read_csv(out / "runs.csv")
    for _, row in timing.iterrows():
        g = runs[runs["method"] == row["method"]]["wall_s"]
        assert row["wall_s_sum"] == pytest.approx(g.sum())
        assert row["wall_s_median"] == pytest.approx(g.median())
    assert out / "timing.csv" in again.files and out / "timing.csv" in first.files
    assert len(timing_1) == len(timing)


def test_wall_time_named_in_report_metrics_comes_from_timing():
    """A study that names ``wall_s`` in ``report.metrics`` still gets it in table.md (from
    timing.csv), never in table.csv."""
    st = validate_study(tiny(report={"metrics": ["err_T", "wall_s"]}), "s.yaml")
    res = run_and_report(st)
    md = (res.output / "table.md").read_text()
    timing = pd.read_csv(res.output / "timing.csv")
    assert not [c for c in pd.read_csv(res.output / "table.csv").columns if "wall" in c]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in md.splitlines()
            if line.startswith("| general_motion")]
    header = next(line for line in md.splitlines() if line.startswith("| scenario"))
    col = [c.strip() for c in header.strip("|").split("|")].index("wall_s")
    assert [r[col] for r in rows] == [_fmt(v) for v in timing["wall_s_mean"]]
    assert "differs between executions" in md


def test_a_repaired_log_carries_a_data_section_crc(tmp_path):
    """repair_log writes a data-section CRC, so damage to the repaired file's metadata is
    caught too."""
    path = tmp_path / "run.mcap"
    write_log(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    fixed = tmp_path / "fixed.mcap"
    n = repair_log(cut, fixed)
    assert n == read_log(cut).n_messages and not read_log(fixed).truncated
    fixed.write_bytes(fixed.read_bytes().replace(b'"fx": 500.0', b'"fx": 501.0'))
    assert_damaged(fixed, "data section fails its CRC")
