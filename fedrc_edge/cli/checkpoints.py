"""Checkpoints and models: `inspect`, `evaluate`, `predict`, `export`, and the lists of
`models` and `strategies`."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TypedDict

import typer

from ..files import storage
from ..files.storage import PathOrURL
from .common import (
    LOC,
    LOCAL,
    LOCS,
    ConfigOpt,
    DeviceOpt,
    ForceOpt,
    ImageTopicOpt,
    JsonOpt,
    LabelSpaceOpt,
    MaskTopicOpt,
    MaxChunkOpt,
    MaxPixelsOpt,
    TrustedKeysOpt,
    decode_limits,
    emit,
    roster_from,
    topics,
    warn,
)

if TYPE_CHECKING:
    from ..applications.evaluation import Evaluation
    from ..strategies.params import Param


def inspect(
    file: Annotated[PathOrURL, typer.Argument(**LOCS,
                                              help="A .fedrc checkpoint or an .mcap vehicle log.")],
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    as_json: JsonOpt = False,
) -> None:
    """Show a checkpoint's header and signature, or a vehicle log's vehicle, topics, pairs
    and damage."""
    from ..applications.inspect import inspect_file

    doc, human = inspect_file(file, decode_limits(max_pixels, max_chunk_bytes))
    emit(doc, as_json, human)


def metrics_lines(doc: Evaluation) -> list[str]:
    def f(v: float | None) -> str:
        return "   n/a" if v is None else f"{v:6.2f}"

    lines = [f"{doc['frames']} frames ({doc['skipped']} skipped)",
             f"{'':<12} {'mIoU':>6} {'mPre':>6} {'mRec':>6} {'mF1':>6}"]
    for d, label in ((doc["paper"], "paper Eq.17"), (doc["dataset"], "dataset")):
        lines.append(f"{label:<12} {f(d['mIoU'])} {f(d['mPrecision'])} {f(d['mRecall'])} "
                     f"{f(d['mF1'])}  over {d['covers']['mIoU']} classes; mPre/mF1 with "
                     f"never-predicted classes left out: {f(d['mPrecision_literal']).strip()}"
                     f"/{f(d['mF1_literal']).strip()}")
    lines.append(f"{'class':<16} {'IoU(paper)':>10} {'IoU(data)':>10} {'F1(data)':>9}")
    p, q = doc["paper"]["per_class"], doc["dataset"]["per_class"]
    for i, c in enumerate(doc["classes"]):
        lines.append(f"{c:<16} {f(p['IoU'][i]):>10} {f(q['IoU'][i]):>10} {f(q['F1'][i]):>9}")
    return lines


def group_lines(doc: Evaluation) -> list[str]:
    """The per-folder table of `evaluate --by-folder`, and the worst folder per metric."""
    def f(v: float | None) -> str:
        return "     -" if v is None else f"{v:6.2f}"

    lines = [f"{'folder':<20} {'frames':>6} {'mIoU':>6} {'mF1':>6} {'mIoU':>6} {'mF1':>6}"
             "   (paper | dataset)"]
    for name, g in doc.get("groups", {}).items():
        lines.append(f"{name:<20} {g['frames']:>6} {f(g['paper']['mIoU'])} "
                     f"{f(g['paper']['mF1'])} {f(g['dataset']['mIoU'])} "
                     f"{f(g['dataset']['mF1'])}")
    for definition in ("paper", "dataset"):
        worst = doc.get("worst", {}).get(definition, {})
        lines.append(f"worst ({definition}): " + ", ".join(
            f"{metric} {w['value']:.2f} in {w['group']}" for metric, w in worst.items()))
    return lines


def evaluate(
    checkpoint: Annotated[PathOrURL, typer.Argument(**LOCS, help="A .fedrc checkpoint.")],
    logdirs: Annotated[list[PathOrURL], typer.Argument(**LOCS, help="Labelled test log folders.")],
    label_space: LabelSpaceOpt = None,
    image_topic: ImageTopicOpt = "/camera/image",
    mask_topic: MaskTopicOpt = "/camera/labels",
    device: DeviceOpt = "auto",
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    confusion: Annotated[
        Path | None, typer.Option("--confusion", **LOCAL, help="Also draw the confusion matrix, "
                                                      "normalised per ground-truth class, as "
                                                      "a PNG.")
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing --confusion "
                                                        "PNG.")] = False,
    trusted_keys: TrustedKeysOpt = None,
    by_folder: Annotated[bool, typer.Option(
        "--by-folder", help="Also score each immediate subfolder of each log folder (a city "
                            "or a sequence) as its own group, and name the worst.")] = False,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """mIoU, mPrecision, mRecall and mF1 in percent, overall and per class: the paper's
    per-image means (Eq. 17) and the standard dataset-level confusion-matrix figures. A
    signed checkpoint whose signature fails is refused."""
    from ..applications.evaluation import evaluate as do_eval
    from ..files.guards import check_output
    from ..runtime.progress import progress
    from ..vehicle_logs.fleet import find_logs

    if confusion is not None:
        check_output(confusion, [checkpoint, *logdirs], force, "--confusion")

    with progress("fedrc evaluate", not as_json) as sink:
        sink.phase("evaluation", len(find_logs(logdirs)), "logs")
        doc = do_eval(checkpoint, logdirs, label_space, device, topics(image_topic, mask_topic),
                      progress=lambda note: sink.advance(1, storage.name(note)),
                      limits=decode_limits(max_pixels, max_chunk_bytes),
                      roster=roster_from(trusted_keys),
                      by_folder=by_folder)
    lines = metrics_lines(doc)
    if by_folder:
        lines += group_lines(doc)
    if confusion is not None:
        from ..experiments.report import plot_confusion

        plot_confusion(doc["confusion"], doc["classes"], confusion,
                       f"{storage.name(storage.location(checkpoint))}: confusion over "
                       f"{doc['frames']} frames")
        doc["confusion_png"] = str(confusion)
        lines.append(f"confusion matrix: {confusion}")
    emit(doc, as_json, "\n".join(lines))


def predict(
    checkpoint: Annotated[PathOrURL, typer.Argument(**LOCS, help="A .fedrc checkpoint.")],
    logdirs: Annotated[list[PathOrURL], typer.Argument(**LOCS,
                                                       help="Log folders (or .mcap files).")],
    out: Annotated[PathOrURL, typer.Option("--out", **LOC, help="The prediction MCAP to write.")],
    label_space: LabelSpaceOpt = None,
    image_topic: ImageTopicOpt = "/camera/image",
    mask_topic: MaskTopicOpt = "/camera/labels",
    device: DeviceOpt = "auto",
    max_pixels: MaxPixelsOpt = 64_000_000,
    max_chunk_bytes: MaxChunkOpt = 1 << 30,
    force: ForceOpt = False,
    trusted_keys: TrustedKeysOpt = None,
    config: ConfigOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """Run the model over the logs and write an MCAP that Foxglove opens as is: the camera
    image, the predicted class ids (mono8), a colour overlay, and where a mask exists the
    ground truth, an error image (green right, red wrong) and the frame's metrics, on the
    input's timestamps."""
    from ..applications.prediction import PredictOptions
    from ..applications.prediction import predict as do_predict
    from ..runtime.progress import progress
    from ..vehicle_logs.fleet import find_logs

    opts = PredictOptions(label_space, device, topics(image_topic, mask_topic),
                          decode_limits(max_pixels, max_chunk_bytes), force,
                          roster_from(trusted_keys))
    with progress("fedrc predict", not as_json) as sink:
        sink.phase("prediction", len(find_logs(logdirs)), "logs")
        res = do_predict(checkpoint, logdirs, out, opts,
                         progress=lambda n: sink.advance(1, storage.name(n)))
    if res.unscored:
        warn([f"{res.unscored} labelled frame(s) have masks in a label space the model does "
              "not predict: predicted, not scored"])
    emit(res.to_json(), as_json, f"wrote {res.path}: {res.frames} frames ({res.labelled} "
         "with ground truth); open it in Foxglove\n" + "\n".join(
             f"  {k:<13} {t}" for k, t in res.topics.items()))


def export(
    checkpoint: Annotated[PathOrURL, typer.Argument(**LOCS,
                                                    help="A global (or edge) .fedrc checkpoint.")],
    onnx: Annotated[
        PathOrURL | None, typer.Option("--onnx", **LOC,
                                       help="Write the model as ONNX (needs the onnx "
                                                 "extra).")
    ] = None,
    torchscript: Annotated[
        PathOrURL | None, typer.Option("--torchscript", **LOC,
                                       help="Write the model as TorchScript.")
    ] = None,
    force: ForceOpt = False,
    trusted_keys: TrustedKeysOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """The model a vehicle runs: ONNX (or TorchScript) with its preprocessing (input size,
    mean/std, label space and classes) recorded in the file's metadata. This is how the
    global model goes back to the fleet; a signed checkpoint whose signature fails is
    refused."""
    from ..applications.model_export import export as do_export

    res = do_export(checkpoint, onnx, torchscript, force, roster_from(trusted_keys))
    m = res.metadata
    lines = [f"wrote {p}" for p in (res.onnx, res.torchscript) if p]
    lines.append(f"  {m['fedrc.model']}, input {m['fedrc.input_size']} RGB, mean "
                 f"{m['fedrc.mean']}, std {m['fedrc.std']}, label space {m['fedrc.label_space']}")
    emit(res.to_json(), as_json, "\n".join(lines))


def models(as_json: JsonOpt = False) -> None:
    """List the models with their parameter counts."""
    from ..models import MODELS

    rows = [{"name": spec.name, "backbone": spec.backbone, "parameters": spec.parameters,
             "summary": spec.summary} for spec in MODELS.values()]
    human = "\n".join(f"{r['name']:<26} {r['parameters']:>11,} params  {r['summary']}"
                      for r in rows) + "\n(parameter counts with 19 classes)"
    emit({"models": rows}, as_json, human)


class ParamRow(TypedDict):
    name: str
    default: float | str
    range: str
    help: str


def _param_rows(params: tuple[Param, ...]) -> list[ParamRow]:
    return [ParamRow(name=p.name, default=p.default, range=p.range_text(), help=p.help)
            for p in params]


class StrategyRow(TypedDict):
    """One algorithm in `fedrc strategies --json`."""

    name: str
    summary: str
    reference: str
    weighting: str
    tiers: str | None
    tier_choices: list[str]
    params: list[ParamRow]
    state: dict[str, list[str]]  # vehicle, edge, cloud, upward: the tensors kept


class WeightingRow(TypedDict):
    """One weighting in `fedrc strategies --json`."""

    name: str
    summary: str
    reference: str
    params: list[ParamRow]


def strategies(as_json: JsonOpt = False) -> None:
    """List the federated algorithms: parameters (default and range), default weighting,
    the tiers their server rule can act at, and the state they keep; then the weightings
    any of them can use (--weighting), with their parameters; then the update codecs
    (--compress), with theirs."""
    from ..maths.weight_bound import DEFAULT_BOUND
    from ..strategies import ALGORITHMS
    from ..strategies.params import MAX_WEIGHT
    from ..strategies.weightings import WEIGHTINGS

    rows: list[StrategyRow] = []
    for cls in ALGORITHMS.values():
        s = cls()
        rows.append(StrategyRow(
            name=cls.name, summary=cls.summary, reference=cls.reference,
            weighting=cls.default_weighting, tiers=cls.default_tiers,
            tier_choices=list(cls.tier_choices),
            params=_param_rows(cls.params),
            state={"vehicle": list(cls.vehicle_state), "edge": list(s.node_state("edge")),
                   "cloud": list(s.node_state("cloud")), "upward": list(s.upward())}))
    lines = []
    for r in rows:
        tiers = f", server rule at {r['tiers']} ({' | '.join(r['tier_choices'])})" \
            if r["tiers"] else ""
        lines.append(f"{r['name']:<9} {r['summary']}  [weighting {r['weighting']}{tiers}]")
        lines += [f"          {p['name']} = {p['default']} in {p['range']}: {p['help']}"
                  for p in r["params"]]
    weightings = [WeightingRow(name=w.name, summary=w.summary, reference=w.reference,
                               params=_param_rows(w.params)) for w in WEIGHTINGS.values()]
    lines.append("weightings (--weighting; their parameters with --param):")
    for w in weightings:
        lines.append(f"  {w['name']:<10} {w['summary']}  [{w['reference']}]")
        lines += [f"          {p['name']} = {p['default']} in {p['range']}: {p['help']}"
                  for p in w["params"]]
    bound = _param_rows((MAX_WEIGHT,))[0]
    lines.append(f"every strategy, any weighting: {bound['name']} in {bound['range']}: "
                 f"{bound['help']} (fedrc init: "
                 f"{'none' if DEFAULT_BOUND is None else format(DEFAULT_BOUND, 'g')}, unless "
                 "--max-weight; absent: no bound; at the cloud an edge's n is held to plausible "
                 "limits instead: formats/strategies.md)")
    from ..codecs import CODECS

    codecs = [WeightingRow(name=c.name, summary=c.summary, reference="formats/codecs.md",
                           params=_param_rows(c.params)) for c in CODECS.values()]
    lines.append("update codecs (--compress CODEC[:PARAM=VALUE,...] at fedrc init, cloud "
                 "start or ingest):")
    for c in codecs:
        lines.append(f"  {c['name']:<10} {c['summary']}")
        lines += [f"          {p['name']} = {p['default']} in {p['range']}: {p['help']}"
                  for p in c["params"]]
    emit({"strategies": rows, "weightings": weightings, "codecs": codecs,
          "bound": {**bound, "init_default": DEFAULT_BOUND}}, as_json, "\n".join(lines))
