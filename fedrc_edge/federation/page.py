"""A federation's status page (`fedrc status --html DIR`, `fedrc cloud run --status-page`):
one static HTML file made from `fedrc status`'s document alone, for a bucket's static
hosting or a shared folder.

No server and nothing from the network: the page's own Content-Security-Policy allows only
its one style block (by hash) and its pictures (PNG, as ``data:`` URIs, also written beside
it), and it has no script, so it works offline and under the strictest policy. Grid cells
carry ``data-edge``, ``data-round`` and ``data-status`` so scripts and tests can read it.
"""

from __future__ import annotations

import base64
import hashlib
import html
import io
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from ..files import storage
from ..formats.federation import IgnoredDoc, OutcomeDoc
from .status import FederationStatus, RoundStatus

STYLE = """
.failing{border:2px solid #b00020;padding:.5em;background:#fff0f0}
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em; color: #1d2733; }
h1 { font-size: 1.4em; margin: 0 0 .2em; } h2 { font-size: 1.1em; margin: 1.4em 0 .4em; }
table { border-collapse: collapse; } td, th { border: 1px solid #c9d1da; padding: 3px 7px; }
th { background: #eef2f6; text-align: left; } .muted { color: #667; }
td.cell { text-align: center; min-width: 5.5em; }
.merged { background: #d6f2dc; } .refused { background: #f8d4d4; }
.late { background: #fbedc5; } .missing { background: #eceff2; color: #889; }
.pending { background: #dde9fb; } .trust-signed { color: #17632b; }
.trust-unsigned { color: #9b2c2c; } img { max-width: 46em; display: block; }
code { font-size: .95em; }
""".strip()


@dataclass(frozen=True)
class Page:
    """The page and the pictures it shows (file name -> PNG bytes)."""

    html: str
    pictures: Mapping[str, bytes]


def render(doc: FederationStatus, generated_at: float, by: str,
           failing: tuple[int, float, str, str] | None = None) -> Page:
    """The page of a `fedrc status` document; ``by`` says what wrote it (``fedrc status``
    or the cloud's step) and ``generated_at`` when; ``failing`` (steps failed in a row,
    since when, the last error's kind and message) puts a banner on top."""
    rounds = list(doc["rounds"])
    edges = _edges(doc)
    pictures = {"weights.png": _weights_png(rounds, edges),
                "scores.png": _scores_png(rounds)}
    body = [
        f"<h1>Federation <code>{_e(doc['federation'])}</code></h1>",
        f"<p class=\"muted\">Round {doc['round']}{' (ended)' if doc['ended'] else ''}. "
        f"Page written {_utc(generated_at)} by {_e(by)}{_last_step(by, generated_at)}.</p>",
        *([] if failing is None else [
            f"<p class=\"failing\" id=\"failing\"><strong>The cloud's step is failing:</strong> "
            f"{failing[0]} step(s) in a row since {_utc(failing[1])}; the last error "
            f"({_e(failing[2])}): {_e(failing[3])}</p>"]),
        _rules(doc), "<h2>Edges by round</h2>", _grid(rounds, edges), _last_seen(rounds, edges),
        "<h2>Rounds</h2>", _rounds_table(rounds, doc.get("started_at")),
        "<h2>Cloud weights by round</h2>",
        _img(pictures["weights.png"], "the cloud's weight of each edge, by round"),
        "<h2>Scores by round</h2>",
        _img(pictures["scores.png"], "the global's mIoU by round, overall and per city"),
        "<h2>Ignored objects</h2>", _ignored(doc, rounds)]
    digest = base64.b64encode(hashlib.sha256(STYLE.encode()).digest()).decode()
    csp = f"default-src 'none'; style-src 'sha256-{digest}'; img-src data:"
    page = ("<!doctype html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<meta http-equiv=\"Content-Security-Policy\" content=\"{csp}\">"
            f"<title>fedrc federation {_e(doc['federation'])}</title>"
            f"<style>{STYLE}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")
    return Page(page, pictures)


def _last_step(by: str, when: float) -> str:
    """The cloud's step writes the page after each close and at least every 10 minutes
    while it runs (at every `--once` run), so the page's time says the step still runs."""
    return (f": the cloud's step last ran {_utc(when)} (it rewrites this page at each close "
            "and at least every 10 minutes)") if by.startswith("the cloud") else ""


def write(out_dir: storage.Location, page: Page) -> None:
    """``index.html`` and its pictures into a folder or prefix, each replaced atomically."""
    storage.ensure_folder(out_dir)
    for name, data in page.pictures.items():
        storage.write_bytes(storage.join(out_dir, name), data, force=True)
    storage.write_bytes(storage.join(out_dir, "index.html"), page.html.encode(), force=True)


def _e(text: object) -> str:
    return html.escape(str(text), quote=True)


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%SZ", time.gmtime(t))


def _edges(doc: FederationStatus) -> list[str]:
    """The roster's edges, and any other id a round lists (an unsigned federation)."""
    ids = {i for i in (doc.get("roster") or []) if i != "cloud"}
    ids |= {e["id"] for rd in doc["rounds"] for e in rd["edges"]}
    return sorted(ids)


def _rules(doc: FederationStatus) -> str:
    r = doc["rules"]
    deadline = "none" if r["deadline_s"] is None else f"{r['deadline_s']:g} s"
    robust = dict(r.get("robust") or {"rule": "the weighted mean (none)"})
    rule = ", ".join([str(robust.pop("rule")), *(f"{k}={v}" for k, v in robust.items())])
    trust = "trust-signed" if doc["signed"] else "trust-unsigned"
    return ("<table>"
            f"<tr><th>quorum</th><td>{r['quorum']} (at the deadline at least "
            f"{r['min_edges']})</td></tr>"
            f"<tr><th>deadline</th><td>{deadline}</td></tr>"
            f"<tr><th>rounds</th><td>{r['rounds'] if r['rounds'] is not None else 'no end'}"
            "</td></tr>"
            f"<tr><th>robust rule</th><td>{_e(rule)}</td></tr>"
            f"<tr><th>signed</th><td class=\"{trust}\">{_e(doc['trust'])}</td></tr>"
            f"<tr><th>roster</th><td>{_e(', '.join(doc.get('roster') or ['none']))}</td></tr>"
            "</table>")


def _status_of(rd: RoundStatus, edge: str) -> OutcomeDoc | None:
    return next((e for e in rd["edges"] if e["id"] == edge), None)


def _grid(rounds: Sequence[RoundStatus], edges: list[str]) -> str:
    head = "".join(f"<th>round {rd['round']}</th>" for rd in rounds[1:])
    rows = []
    for edge in edges:
        cells = []
        for rd in rounds[1:]:
            e = _status_of(rd, edge)
            status = "missing" if e is None else e["status"]
            text, title = status, ""
            if e is not None and status == "merged" and e["weight"] is not None:
                text = f"merged {e['weight']:.3f}"
            if e is not None and status == "refused":
                text, title = f"refused: {e.get('kind')}", str(e.get("reason") or "")
            cells.append(f"<td class=\"cell {status}\" data-edge=\"{_e(edge)}\" "
                         f"data-round=\"{rd['round']}\" data-status=\"{status}\" "
                         f"title=\"{_e(title)}\">{_e(text)}</td>")
        rows.append(f"<tr><th>{_e(edge)}</th>{''.join(cells)}</tr>")
    return f"<table id=\"grid\"><tr><th>edge</th>{head}</tr>{''.join(rows)}</table>"


def _last_seen(rounds: Sequence[RoundStatus], edges: list[str]) -> str:
    newest = max(rd["round"] for rd in rounds)
    items = []
    for edge in edges:
        seen = [rd["round"] for rd in rounds
                if (e := _status_of(rd, edge)) is not None and e["status"] != "refused"]
        if not seen:
            items.append(f"<li>{_e(edge)}: never contributed</li>")
            continue
        ago = newest - max(seen)
        when = "in the newest round" if ago == 0 else f"{ago} round{'s' * (ago != 1)} ago"
        items.append(f"<li data-edge=\"{_e(edge)}\">{_e(edge)}: last contributed to round "
                     f"{max(seen)} ({when})</li>")
    return f"<ul id=\"last\">{''.join(items)}</ul>"


def _rounds_table(rounds: Sequence[RoundStatus], started_at: str | None) -> str:
    rows = []
    previous = _parse(started_at)
    for rd in rounds[1:]:
        closed = _parse(rd.get("closed_at"))
        took = "" if closed is None or previous is None else f"{closed - previous:.0f} s"
        scores = _score_text(rd.get("metrics"))
        failed = rd.get("eval_error")
        if failed:
            scores = f"evaluation failed ({failed['kind']}): {failed['message']}"
        sha = rd["global_sha256"]
        moved = rd.get("bytes") or {}
        down = moved.get("down_per_edge")
        mib = "" if not moved else f"{(moved.get('up') or 0) / 2**20:.2f} / " + (
            "?" if down is None else f"{down / 2**20:.2f}")
        rows.append(f"<tr data-round=\"{rd['round']}\"><td>{rd['round']}</td>"
                    f"<td>{_e(rd.get('closed_at') or 'open')}</td>"
                    f"<td>{_e(rd.get('closed_by') or '')}</td><td>{took}</td>"
                    f"<td><code>{_e(sha[:12]) if sha else ''}</code></td>"
                    f"<td>{_e(scores)}</td><td>{_e(mib)}</td></tr>")
        previous = closed if closed is not None else previous
    return ("<table id=\"rounds\"><tr><th>round</th><th>closed</th><th>by</th>"
            "<th>time to close</th><th>global sha256</th><th>scores (paper mIoU)</th>"
            "<th>MiB up / down an edge</th></tr>"
            + "".join(rows) + "</table>")


def _parse(stamp: str | None) -> float | None:
    if not stamp:
        return None
    import calendar

    return float(calendar.timegm(time.strptime(stamp, "%Y-%m-%dT%H:%M:%SZ")))


def _score_text(metrics: Mapping[str, Any] | None) -> str:
    if not metrics:
        return ""
    text = f"{metrics['paper']['mIoU']:.2f}"
    worst = (metrics.get("worst") or {}).get("paper", {}).get("mIoU")
    if worst:
        text += f"; worst city {worst['group']} {worst['value']:.2f}"
    return text


def _ignored(doc: FederationStatus, rounds: Sequence[RoundStatus]) -> str:
    found: list[tuple[int | None, IgnoredDoc]] = [(None, i) for i in doc["ignored"]]
    found += [(rd["round"], i) for rd in rounds for i in rd.get("ignored", [])]
    total = sum(rd.get("ignored_count", len(rd.get("ignored", []))) for rd in rounds) \
        + len(doc["ignored"])
    if not found:
        return "<p id=\"ignored\">None: every object the readers found was attributable.</p>"
    rows = "".join(f"<tr><td>{'' if r is None else r}</td><td><code>{_e(i['path'])}</code>"
                   f"</td><td>{_e(i['claims'])}</td><td>{_e(i['kind'])}</td></tr>"
                   for r, i in found)
    return (f"<p>{total} foreign object(s); the first of each round:</p><table id=\"ignored\">"
            "<tr><th>round</th><th>path</th><th>claims</th><th>kind</th></tr>"
            f"{rows}</table>")


def _img(png: bytes, alt: str) -> str:
    return f"<img alt=\"{_e(alt)}\" src=\"data:image/png;base64,{base64.b64encode(png).decode()}\">"


def _figure() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 2.8), dpi=100)
    return plt, fig, ax


def _png(plt: Any, fig: Any) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def _weight(outcome: OutcomeDoc | None) -> float:
    return 0.0 if outcome is None or outcome["weight"] is None else float(outcome["weight"])


def _weights_png(rounds: Sequence[RoundStatus], edges: list[str]) -> bytes:
    plt, fig, ax = _figure()
    closed = [rd for rd in rounds[1:] if rd.get("global_sha256")]
    bottom = [0.0] * len(closed)
    for edge in edges:
        w = [_weight(_status_of(rd, edge)) for rd in closed]
        ax.bar([rd["round"] for rd in closed], w, bottom=bottom, label=edge)
        bottom = [b + x for b, x in zip(bottom, w, strict=True)]
    ax.set_xticks([rd["round"] for rd in closed])
    ax.set_xlabel("round")
    ax.set_ylabel("cloud weight")
    ax.set_ylim(0, 1.05)
    if edges:
        ax.legend(loc="upper left", bbox_to_anchor=(1, 1), fontsize=8)
    return _png(plt, fig)


def _scores_png(rounds: Sequence[RoundStatus]) -> bytes:
    plt, fig, ax = _figure()
    scored = [(rd["round"], m) for rd in rounds[1:] if (m := rd.get("metrics"))]
    xs = [r for r, _ in scored]
    if scored:
        ax.plot(xs, [m["paper"]["mIoU"] for _, m in scored], "k-o", label="all")
        names = sorted({g for _, m in scored for g in m.get("groups", {})})
        for name in names:
            ys = [g["paper"].get("mIoU") if (g := m.get("groups", {}).get(name)) else None
                  for _, m in scored]
            ax.plot(xs, [float("nan") if y is None else y for y in ys], "--o", label=name)
        ax.legend(loc="upper left", bbox_to_anchor=(1, 1), fontsize=8)
    else:
        ax.text(0.5, 0.5, "no scores: start the federation with --eval-logs", ha="center",
                va="center", transform=ax.transAxes)
    ax.set_xticks(xs)
    ax.set_xlabel("round")
    ax.set_ylabel("mIoU (paper, %)")
    return _png(plt, fig)
