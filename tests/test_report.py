"""``oodd-logs report`` read as a person reads it: the HTML parsed, every image decoded, the numbers
in its tables checked against the sidecar and the log, the page rendered in headless Chromium.

One scan of the bundled sample serves every test; variants of its sidecar (another source path,
the per-feature fields of attribution) are written from it with the plain mcap library.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import math
import os
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from conftest import run_cli

ROOT = Path(__file__).resolve().parents[1]
LOG = ROOT / "samples" / "cartpole-test-length1.4.mcap"
NOMINAL = ROOT / "samples" / "cartpole-test-nominal.mcap"
MODEL = ROOT / "samples" / "cartpole.oodd.pt"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------------- reading HTML
class _Page(HTMLParser):
    """Tables (by class, rows of cell texts), images (alt, src), paragraphs' text and every tag."""

    def __init__(self) -> None:
        super().__init__()
        self.tables: list[tuple[str, list[list[str]]]] = []
        self.images: list[tuple[str, str]] = []
        self.tags: list[tuple[str, dict[str, str]]] = []
        self.text: list[str] = []
        self._row: list[str] | None = None
        self._cell: list[str] | None = None

    def handle_starttag(self, tag, attrs):
        a = {k: v or "" for k, v in attrs}
        self.tags.append((tag, a))
        if tag == "table":
            self.tables.append((a.get("class", ""), []))
        elif tag == "tr":
            self._row = []
        elif tag in ("td", "th"):
            self._cell = []
        elif tag == "img":
            self.images.append((a.get("alt", ""), a.get("src", "")))

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row.append("".join(self._cell).strip())
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[-1][1].append(self._row)
            self._row = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell.append(data)
        self.text.append(data)

    def table(self, cls: str) -> list[list[str]]:
        """The rows (header first) of every table of class ``cls``, concatenated."""
        found = [rows for c, rows in self.tables if cls in c.split()]
        assert found, f"no table of class {cls!r}"
        return [r for rows in found for r in rows]

    def all_tables(self, cls: str) -> list[list[list[str]]]:
        return [rows for c, rows in self.tables if cls in c.split()]


def _parse(path) -> _Page:
    p = _Page()
    p.feed(Path(path).read_text(encoding="utf-8"))
    p.close()
    return p


def _decode(png: bytes) -> np.ndarray:
    """A PNG's pixels, checked to be a real picture: decodes, has size, is not one flat colour."""
    import matplotlib.image as mpimg

    assert png.startswith(PNG_MAGIC)
    img = mpimg.imread(io.BytesIO(png), format="png")
    assert img.ndim == 3 and img.shape[0] >= 100 and img.shape[1] >= 200, img.shape
    assert float(img[..., :3].std()) > 0.02, "a blank image"
    return img


def _images(page: _Page) -> list[tuple[str, np.ndarray]]:
    out = []
    for alt, src in page.images:
        assert src.startswith("data:image/png;base64,"), f"image {alt!r} is not embedded: {src[:60]}"
        out.append((alt, _decode(base64.b64decode(src.split(",", 1)[1], validate=True))))
    return out


# ------------------------------------------------------------------------------------ sidecar variants
def _rewrite(src: Path, dst: Path, *, metadata=None, snippet=None, span=None) -> None:
    """Copy a sidecar with its merged ``oodd`` record updated and its snippet / span messages
    passed through ``snippet(dict)`` / ``span(dict)``."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f:
        reader = make_reader(f)
        md: dict[str, str] = {}
        for rec in reader.iter_metadata():
            if rec.name == "oodd":
                md.update(rec.metadata)
        md.update(metadata or {})
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=True))
    with open(dst, "wb") as out:
        w = Writer(out)
        w.start(profile="", library="test")
        w.add_metadata("oodd", md)
        schema_ids, channel_ids = {}, {}
        for sid, s in summary.schemas.items():
            schema_ids[sid] = w.register_schema(name=s.name, encoding=s.encoding, data=s.data)
        for cid, c in summary.channels.items():
            channel_ids[cid] = w.register_channel(topic=c.topic, message_encoding=c.message_encoding,
                                                  schema_id=schema_ids[c.schema_id])
        for _schema, channel, msg in messages:
            data = msg.data
            edit = {"/oodd/snippets": snippet, "/oodd/spans": span}.get(channel.topic)
            if edit is not None:
                data = json.dumps(edit(json.loads(data))).encode()
            w.add_message(channel_id=channel_ids[channel.id], log_time=msg.log_time, data=data,
                          publish_time=msg.publish_time, sequence=msg.sequence)
        w.finish()


@pytest.fixture(scope="module")
def scanned(tmp_path_factory):
    """The bundled sample scanned with the bundled model, and its HTML report."""
    d = tmp_path_factory.mktemp("report")
    run_cli(["scan", str(LOG), "--model", str(MODEL), "--out-dir", str(d), "--rerun", "none"])
    sidecar = d / "cartpole-test-length1.4.oodd.mcap"
    r = run_cli(["report", str(sidecar), "--json"])
    doc = json.loads(r.stdout)
    return sidecar, Path(doc["report"]), doc


def _sha(p) -> str:
    return hashlib.sha256(Path(p).read_bytes()).hexdigest()


def _severity_order(spans):
    return sorted(spans, key=lambda s: -s.peak_score if math.isfinite(s.peak_score) else math.inf)


# ---------------------------------------------------------------------------------------------- tests
def test_html_is_self_contained_and_its_numbers_match_the_sidecar(scanned):
    from oodd_logs.io.reader import read_log
    from oodd_logs.view.sidecar import read_sidecar

    sidecar, report, doc = scanned
    assert report == sidecar.with_name("cartpole-test-length1.4.report.html") and report.is_file()
    side = read_sidecar(sidecar)
    page = _parse(report)
    # nothing to fetch: no scripts, stylesheets, frames or remote references anywhere
    for tag, attrs in page.tags:
        assert tag not in ("script", "link", "iframe", "object", "embed"), tag
        assert attrs.get("src", "data:").startswith("data:"), attrs  # embedded, never a file or URL
        assert attrs.get("href", "#").startswith("#"), attrs
    assert "http://" not in report.read_text() and "https://" not in report.read_text()

    spans = _severity_order(side.spans)
    assert doc["alarms"] == len(side.spans) == 6 and doc["shown"] == 6
    # a state plot, an error plot and an attribution chart per alarm, every one a real picture
    imgs = _images(page)
    assert len(imgs) == 3 * len(spans)
    assert sum(alt.startswith("State of episode") for alt, _ in imgs) == len(spans)
    assert all(sp.attribution for sp in spans)  # the scan recorded what drove every alarm

    # the alarms table: most severe first, steps and peak scores as the sidecar has them
    header, *rows = page.table("alarms")
    assert header[:6] == ["#", "sidecar", "episode", "detected at", "evidence", "peak score"]
    assert len(rows) == len(spans)
    log = read_log(LOG)
    onsets = {e.episode_id: e.onset_step for e in log.episodes}
    for row, sp in zip(rows, spans, strict=True):
        assert int(row[2]) == sp.episode_id and int(row[3]) == sp.detected_at
        assert row[4] == f"{sp.first_step}-{sp.last_step}"
        assert float(row[5]) == pytest.approx(sp.peak_score, rel=1e-3)
        off = sp.detected_at - onsets[sp.episode_id]
        assert row[6].startswith(f"+{off} steps after" if off >= 0 else f"{-off} steps before")
    assert [float(r[5]) for r in rows] == sorted((float(r[5]) for r in rows), reverse=True)

    # the episodes table: snippet and flag counts from the sidecar, onsets from the log
    header, *rows = page.table("episodes")
    assert len(rows) == len(np.unique(side.episode_id))
    for row in rows:
        eid = int(row[1])
        sel = side.episode_id == eid
        ep_spans = [s for s in side.spans if s.episode_id == eid]
        assert int(row[2]) == sel.sum() and int(row[3]) == side.flagged[sel].sum()
        assert int(row[5]) == len(ep_spans) and int(row[6]) == min(s.detected_at for s in ep_spans)
        assert int(row[7]) == onsets[eid]
        after = [s.detected_at for s in ep_spans if s.detected_at >= onsets[eid]]
        assert row[8] == (f"+{min(after) - onsets[eid]}" if after else "no alarm")
    (_h, frow) = page.table("files")
    assert frow[2:] == [str(len(rows)), str(side.num_snippets), str(int(side.flagged.sum())), "6"]

    # per alarm: the errors of the snippet that raised it, against the recorded intervals
    err_tables = page.all_tables("errors")
    assert len(err_tables) == len(spans)
    for table, sp in zip(err_tables, spans, strict=True):
        sel = np.flatnonzero((side.episode_id == sp.episode_id) & (side.last_step == sp.detected_at))
        assert sel.size == 1
        _head, *drows = table
        assert [r[0] for r in drows] == side.detector_names
        for m, r in enumerate(drows):
            assert float(r[1]) == pytest.approx(side.errors[sel[0], m], rel=1e-3)
            assert (r[3] == "yes") == bool(side.verdicts[sel[0], m])
            lo = side.intervals[m][0][0]
            assert r[2].startswith("[-∞, " if lo == -np.inf else f"[{lo:.4g}, ")
    text = " ".join(page.text)
    assert "attribution not recorded by this scan" not in text
    for sp in spans:  # each alarm's leading variable, with its share, as the sidecar has it
        name, share = sp.attribution[0]
        assert [name, f"{share:.3f}"] in [r for t in page.all_tables("attribution") for r in t]
    assert _sha(LOG) in text and side.metadata["artifact_sha256"] in text


def test_max_alarms_keeps_the_most_severe(scanned, tmp_path):
    from oodd_logs.view.sidecar import read_sidecar

    sidecar, _report, _doc = scanned
    out = tmp_path / "top.html"
    r = run_cli(["report", str(sidecar), "-o", str(out), "--max-alarms", "2"])
    assert "(6 alarms, 2 shown)" in r.stdout
    page = _parse(out)
    _h, *rows = page.table("alarms")
    top = _severity_order(read_sidecar(sidecar).spans)[:2]
    assert [int(r[3]) for r in rows] == [s.detected_at for s in top]
    assert len(_images(page)) == 6
    assert "4 less severe alarm(s) not shown" in " ".join(page.text)


def test_several_sidecars_make_one_report(scanned, tmp_path):
    sidecar, _report, _doc = scanned
    other = tmp_path / "again.oodd.mcap"
    _rewrite(sidecar, other)
    r = run_cli(["report", str(sidecar), str(other)], code=2)
    assert "-o FILE" in r.output
    out = tmp_path / "both.html"
    doc = json.loads(run_cli(["report", str(sidecar), str(other), "-o", str(out), "--max-alarms", "1",
                              "--json"]).stdout)
    assert doc["alarms"] == 12 and doc["shown"] == 1
    page = _parse(out)
    _h, *files = page.table("files")
    assert [f[0] for f in files] == [sidecar.name, other.name] and [f[5] for f in files] == ["6", "6"]
    assert len(page.table("episodes")) == 1 + 2 * 6


def test_missing_source_log_still_writes_the_report(scanned, tmp_path):
    sidecar, _report, _doc = scanned
    moved = tmp_path / "moved.oodd.mcap"
    _rewrite(sidecar, moved, metadata={"input_path": str(tmp_path / "gone" / "run.mcap"), "input_file": "run.mcap"})
    out = tmp_path / "moved.html"
    r = run_cli(["report", str(moved), "-o", str(out), "--max-alarms", "2"])
    assert "source log not found" in r.stderr and str(tmp_path / "gone" / "run.mcap") in r.stderr
    page = _parse(out)
    text = " ".join(page.text)
    assert "Source log missing" in text and "state plots left out" in text
    imgs = _images(page)
    assert len(imgs) == 4 and not any(alt.startswith("State") for alt, _ in imgs)  # error plots, attribution remain
    assert all(r[6].startswith("unknown") for r in page.table("alarms")[1:])

    # --log names it: the state plots are back; another log is refused by its hash
    run_cli(["report", str(moved), "-o", str(out), "--log", str(LOG), "--max-alarms", "2"])
    assert sum(alt.startswith("State") for alt, _ in _images(_parse(out))) == 2
    r = run_cli(["report", str(moved), "-o", str(out), "--log", str(NOMINAL), "--max-alarms", "1"])
    assert "is not the log that was scanned" in r.stderr
    assert not any(alt.startswith("State") for alt, _ in _images(_parse(out)))


def test_markdown_writes_its_pngs_beside_it(scanned, tmp_path):
    from oodd_logs.view.sidecar import read_sidecar

    sidecar, _report, _doc = scanned
    out = tmp_path / "ticket.md"
    for _ in range(2):  # a second run replaces its own files
        doc = json.loads(run_cli(["report", str(sidecar), "-o", str(out), "--max-alarms", "2", "--json"]).stdout)
    text = out.read_text()
    assert doc["report"] == str(out) and len(doc["images"]) == 6
    refs = [line.split("](", 1)[1].rstrip(")") for line in text.splitlines() if line.startswith("![")]
    assert sorted(refs) == sorted(os.path.basename(p) for p in doc["images"])
    for ref in refs:
        assert (tmp_path / ref).parent == out.parent
        _decode((tmp_path / ref).read_bytes())
    top = _severity_order(read_sidecar(sidecar).spans)[0]
    assert f"| 1 | {sidecar.name} | {top.episode_id} | {top.detected_at} |" in text
    assert "<img" not in text and "base64" not in text


def test_refuses_to_write_over_its_inputs_or_other_files(scanned, tmp_path):
    sidecar, _report, _doc = scanned
    before = _sha(sidecar)
    r = run_cli(["report", str(sidecar), "-o", str(sidecar)], code=1)
    assert r.output.strip().count("\n") == 0 and "refusing to write a report over it" in r.output
    log_copy = tmp_path / "run.mcap"
    shutil.copy(LOG, log_copy)
    r = run_cli(["report", str(sidecar), "-o", str(log_copy), "--log", str(log_copy)], code=1)
    assert "refusing to write a report over it" in r.output
    notes = tmp_path / "notes.html"
    notes.write_text("<html>my notes</html>")
    r = run_cli(["report", str(sidecar), "-o", str(notes)], code=1)
    assert "pass --force" in r.output and notes.read_text() == "<html>my notes</html>"
    doc_page = tmp_path / "howto.md"  # a document about the command is not one of its reports
    shutil.copy(ROOT / "docs" / "report.md", doc_page)
    r = run_cli(["report", str(sidecar), "-o", str(doc_page)], code=1)
    assert "pass --force" in r.output and doc_page.read_bytes() == (ROOT / "docs" / "report.md").read_bytes()
    assert _sha(sidecar) == before and _sha(log_copy) == _sha(LOG)
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


@pytest.mark.parametrize("kind", ["text", "episode-log", "missing", "cut"])
def test_a_bad_sidecar_is_one_line_and_exit_1(scanned, tmp_path, kind):
    sidecar, _report, _doc = scanned
    bad = tmp_path / "bad.oodd.mcap"
    if kind == "text":
        bad.write_text("not a sidecar\n")
    elif kind == "episode-log":
        bad = LOG
    elif kind == "cut":
        bad.write_bytes(sidecar.read_bytes()[:20])
    r = run_cli(["report", str(bad), "-o", str(tmp_path / "r.html")], code=1)
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {bad}"), r.output
    assert "Traceback" not in r.output and not (tmp_path / "r.html").exists()


def _with_attribution(sidecar: Path, dst: Path) -> list[str]:
    """The sidecar with the per-feature fields of attribution: per snippet one error per feature
    (derived from the detectors' errors, so they differ from snippet to snippet), per span the
    features' shares of the summed errors of its snippets."""
    from oodd_logs.view.sidecar import read_sidecar

    side = read_sidecar(sidecar)
    names = json.loads(side.metadata["observation_names"]) + json.loads(side.metadata["action_names"])
    weights = np.linspace(1.0, 2.0, len(names))
    per_snippet: dict[tuple[int, int], list[float]] = {}

    def snippet(m):
        e = np.asarray([x for x in m["errors"] if x is not None], dtype=float)
        fe = [float(e[i % e.size] * w) for i, w in enumerate(weights)]
        per_snippet[(m["episode_id"], m["first_step"])] = fe
        return {**m, "feature_errors": fe}

    def span(m):
        rows = [v for (eid, first), v in per_snippet.items()
                if eid == m["episode_id"] and m["first_step"] <= first <= m["last_step"]]
        total = np.sum(rows, axis=0)
        shares = total / total.sum()
        att = sorted(({"name": n, "share": float(s)} for n, s in zip(names, shares, strict=True)),
                     key=lambda a: -a["share"])
        return {**m, "attribution": att}

    _rewrite(sidecar, dst, metadata={"feature_names": json.dumps(names)}, snippet=snippet, span=span)
    return names


def test_attribution_bar_chart_where_the_scan_recorded_it(scanned, tmp_path):
    from mcap.reader import make_reader

    sidecar, _report, _doc = scanned
    attributed = tmp_path / "cartpole-test-length1.4.oodd.mcap"
    names = _with_attribution(sidecar, attributed)
    out = tmp_path / "att.html"
    run_cli(["report", str(attributed), "-o", str(out), "--max-alarms", "3", "--log", str(LOG)])
    page = _parse(out)
    imgs = _images(page)
    assert sum(alt.startswith("Attribution of alarm") for alt, _ in imgs) == 3
    assert "attribution not recorded by this scan" not in " ".join(page.text)
    assert any(", ".join(names) in t for t in page.text)  # the features listed under what was scanned

    with open(attributed, "rb") as f:
        msgs = [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/oodd/spans"])]
    by_alarm = {(m["episode_id"], m["detected_at"]): m for m in msgs}
    _h, *alarm_rows = page.table("alarms")
    tables = page.all_tables("attribution")
    assert len(tables) == 3
    for row, table in zip(alarm_rows, tables, strict=True):
        want = by_alarm[(int(row[2]), int(row[3]))]["attribution"]
        _head, *arows = table
        assert [r[0] for r in arows] == [a["name"] for a in want]
        assert [float(r[1]) for r in arows] == pytest.approx([a["share"] for a in want], abs=6e-4)


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    return None


def test_the_page_renders_in_headless_chromium(scanned, tmp_path):
    import matplotlib.image as mpimg

    browser = _chromium()
    if browser is None:
        pytest.skip("no chromium on PATH (Debian: apt-get install chromium)")
    _sidecar, report, _doc = scanned
    shot = tmp_path / "shot.png"
    profile = tmp_path / "profile"
    profile.mkdir()
    cmd = [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={profile}", f"--screenshot={shot}", "--window-size=1280,2000", report.as_uri()]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=60, cwd=tmp_path)
    except subprocess.TimeoutExpired:
        pytest.fail("chromium did not finish within 60 s")
    assert shot.is_file(), f"chromium wrote no screenshot (exit {p.returncode}): {p.stderr[-800:]}"
    img = mpimg.imread(shot)
    assert img.shape[:2] == (2000, 1280)
    rgb = img[..., :3]
    ink = (rgb.min(axis=2) < 0.6).mean()  # dark pixels: text, table rules, plot lines
    assert 0.005 < ink < 0.6, f"{ink:.4f} of the page is ink: blank or unreadable"
    # the page below the tables shows plots: colour (the blue traces, red marks) somewhere in it
    colour = (rgb.max(axis=2) - rgb.min(axis=2) > 0.3).mean()
    assert colour > 0.001, "no coloured pixels: the plots did not render"
