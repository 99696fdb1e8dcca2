"""What an operator sees (formats/federation.md §7): the status page and the metrics file of
a signed four-edge federation whose round 2 closed by its deadline with one edge merged,
one refused (its checkpoint changed after signing), one late and one missing, scored per
city at the cloud. The page is checked as HTML against the federation's records, and as a
person sees it, in a real headless Chromium (Debian's), driven by Playwright."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Any

import pytest

from fedrc_edge.cli import main
from fedrc_edge.formats.federation import Layout, read_manifest, read_round
from fedrc_edge.formats.signing import load_signing_key

EDGES = ("A", "B", "C", "D")
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def _ok(args: list[str]) -> None:
    assert main(args) == 0, args


def _logs(example_logs: Path, edge: str) -> Path:
    return {"A": example_logs / "city-a" / "veh-a1", "B": example_logs / "city-b" / "veh-b1",
            "C": example_logs / "city-a" / "veh-a2", "D": example_logs / "city-b" / "veh-b2"
            }[edge]


@pytest.fixture(scope="module")
def watched(tmp_path_factory: pytest.TempPathFactory, example_logs: Path) -> dict[str, Any]:
    d = tmp_path_factory.mktemp("watched")
    keys = d / "keys"
    for who in ("cloud", *EDGES):
        _ok(["keys", "new", "--out", str(keys / who)])
    (d / "roster.toml").write_text("".join(f'{w} = "keys/{w}.pub"\n' for w in ("cloud", *EDGES)))
    g0 = d / "g0.fedrc"
    _ok(["init", "--model", "deeplabv3plus-tiny", "--label-space", "camvid11", "--input-size",
         "32x32", "--out", str(g0), "--sign-key", str(keys / "cloud.key")])
    fed = d / "fed"
    _ok(["cloud", "start", str(fed), "--base", str(g0), "--quorum", "4", "--deadline", "8s",
         "--rounds", "4", "--trusted-keys", str(d / "roster.toml"), "--sign-key",
         str(keys / "cloud.key"), "--eval-logs", str(example_logs / "test"), "--by-folder"])
    cloud = ["cloud", "run", str(fed), "--sign-key", str(keys / "cloud.key"), "--once",
             "--status-page", "--metrics-file", str(d / "cloud.prom")]

    def edge(e: str) -> None:
        _ok(["edge", "run", str(fed), str(_logs(example_logs, e)), "--edge-id", e,
             "--local-steps", "1", "--sign-key", str(keys / f"{e}.key"), "--trusted-keys",
             str(d / "roster.toml"), "--stats-cache", str(d / "cache"), "--once",
             "--metrics-file", str(d / f"edge-{e}.prom")])

    for e in EDGES:
        edge(e)
    _ok(cloud)  # round 1 by quorum
    edge("A")
    edge("B")
    b2 = next((fed / "rounds" / "000002" / "edges" / "B").iterdir())
    data = bytearray(b2.read_bytes())
    data[len(data) // 2] ^= 0xFF  # changed after it was signed
    b2.write_bytes(bytes(data))
    time.sleep(8.1)  # past round 2's deadline; round 3's stays ahead while C and A train
    _ok(cloud)  # round 2 by deadline: A merged, B refused, C and D not in
    layout = Layout(fed)
    manifest = read_manifest(layout)
    g1 = read_round(layout, manifest, 1).global_
    assert g1 is not None
    late = layout.contribution_path(2, "C", manifest.seal_for(
        load_signing_key(keys / "C.key"), 2, "contribution", "C"))
    Path(late).parent.mkdir(parents=True)
    _ok(["ingest", str(_logs(example_logs, "C")), "--base", str(g1.loc), "--edge-id", "C",
         "--local-steps", "1", "--sign-key", str(keys / "C.key"), "--out", str(late),
         "--stats-cache", str(d / "cache")])
    edge("A")  # round 3 open, A pending
    _ok(cloud)  # waiting: the metrics file and (a new process) the page are written again
    page = d / "page"
    _ok(["status", str(fed), "--html", str(page), "--json"])
    return {"fed": fed, "page": page, "dir": d}


def _cells(html: str) -> dict[tuple[str, int], tuple[str, str, str]]:
    from html.parser import HTMLParser

    cells: dict[tuple[str, int], tuple[str, str, str]] = {}

    class Grid(HTMLParser):
        at: tuple[str, int, str] | None = None

        def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
            a = dict(attrs)
            if tag == "td" and a.get("data-edge"):
                self.at = (str(a["data-edge"]), int(str(a["data-round"])), str(a["title"]))
                cells[self.at[:2]] = (str(a["data-status"]), self.at[2], "")

        def handle_data(self, data: str) -> None:
            if self.at is not None:
                status, title, _ = cells[self.at[:2]]
                cells[self.at[:2]] = (status, title, data)
                self.at = None

    Grid().feed(html)
    return cells


def test_the_page_shows_every_edges_round_as_the_records_say(watched: dict[str, Any]) -> None:
    html = (watched["page"] / "index.html").read_text()
    cells = _cells(html)
    status = {k: v[0] for k, v in cells.items()}
    assert {e: status[(e, 1)] for e in EDGES} == dict.fromkeys(EDGES, "merged")
    assert {e: status[(e, 2)] for e in EDGES} == {"A": "merged", "B": "refused",
                                                   "C": "late", "D": "missing"}
    assert {e: status[(e, 3)] for e in EDGES} == {"A": "pending", "B": "missing",
                                                   "C": "missing", "D": "missing"}
    assert cells[("B", 2)][2] == "refused: bad-signature"
    assert "signature" in cells[("B", 2)][1]  # the reason, on hover
    assert cells[("A", 2)][2] == "merged 1.000"
    record = json.loads(next((watched["fed"] / "rounds" / "000002").glob("record.*.json")
                             ).read_text())
    assert record["closed_by"] == "deadline"
    assert set(record["metrics"]["groups"]) == {"city-a", "city-b"}
    assert record["metrics"]["worst"]["paper"]["mIoU"]["group"] in ("city-a", "city-b")
    row = html.split('<tr data-round="2">', 1)[1].split("</tr>", 1)[0]
    assert ">deadline<" in row and record["global_sha256"][:12] in row and "worst city" in row
    assert "D: last contributed to round 1 (2 rounds ago)" in html
    assert "default-src &#x27;none&#x27;" not in html and "default-src 'none'" in html
    assert "<script" not in html and "http://" not in html and "https://" not in html
    cloud_page = (watched["fed"] / "status" / "index.html").read_text()
    assert _cells(cloud_page)[("B", 2)][0] == "refused"  # the cloud's step wrote it too
    assert "the cloud&#x27;s step last ran" in cloud_page or "the cloud's step last ran" in \
        cloud_page


def test_the_metrics_file_is_what_prometheus_reads(watched: dict[str, Any]) -> None:
    from prometheus_client.parser import text_string_to_metric_families

    def read(name: str) -> dict[str, list[Any]]:
        text = (watched["dir"] / name).read_text()
        return {f.name: f.samples for f in text_string_to_metric_families(text)}

    cloud = read("cloud.prom")
    value = {n: s[0].value for n, s in cloud.items() if len(s) == 1}
    assert value["fedrc_round"] == 2 and value["fedrc_federation_ended"] == 0
    assert (value["fedrc_edges_merged"], value["fedrc_edges_refused"],
            value["fedrc_edges_late"]) == (1, 1, 1)
    assert value["fedrc_edges_pending"] == 1  # A, in round 3
    assert cloud["fedrc_last_step_timestamp_seconds"][0].labels["action"] == "waiting"
    record = json.loads(next((watched["fed"] / "rounds" / "000002").glob("record.*.json")
                             ).read_text())
    assert value["fedrc_round_closed_timestamp_seconds"] == record["closed_at"]
    assert "fedrc_step_duration_seconds" in value
    groups = {s.labels["group"] for s in cloud["fedrc_global_miou_percent"]}
    assert groups == {"all", "city-a", "city-b"}
    assert [s.labels["edge"] for s in cloud["fedrc_edge_weight"]] == ["A"]
    edge = read("edge-A.prom")
    assert edge["fedrc_round"][0].value == 3
    assert edge["fedrc_last_step_timestamp_seconds"][0].labels["action"] == "contributed"


def test_the_page_in_a_real_browser(watched: dict[str, Any], tmp_path: Path) -> None:
    """Chromium loads the page offline: every picture decodes (natural width > 0), no
    request leaves the file, and the grid reads as the records say; a screenshot is taken
    (docs/images/federation-status.png was made so)."""
    if not Path(CHROMIUM).is_file():
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    from playwright.sync_api import sync_playwright

    requests: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1100, "height": 900})
        page.on("request", lambda r: requests.append(r.url))
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto((watched["page"] / "index.html").as_uri())
        widths = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
        grid = page.eval_on_selector_all(
            "td.cell", "els => els.map(e => [e.dataset.edge, e.dataset.round, "
                       "e.dataset.status, getComputedStyle(e).backgroundColor])")
        shot = tmp_path / "federation-status.png"
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    assert len(widths) == 2 and all(w > 0 for w in widths), widths
    assert all(u.startswith(("file:", "data:")) for u in requests), requests
    assert not errors, errors  # a style or picture the policy blocked would show here
    seen = {(e, int(r)): s for e, r, s, _ in grid}
    assert seen[("B", 2)] == "refused" and seen[("C", 2)] == "late"
    assert seen[("D", 2)] == "missing" and seen[("A", 3)] == "pending"
    colours = {s: c for _, _, s, c in grid}
    assert len(set(colours.values())) == 5  # the style block applied: one colour a status
    assert shot.stat().st_size > 10_000
