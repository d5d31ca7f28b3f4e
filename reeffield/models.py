"""Models: the manifest, sha256 checks, one ONNX session factory, and the contract check.

A model is found by name in a manifest (``models/manifest.json`` shipped inside the package, or
the folder in ``$REEFFIELD_MODELS``), in the user's folder (``reeffield models add``), or given as a
path to an ``.onnx`` file. Before a session is made, the file's sha256 must match its manifest entry
and the graph must honour the contract in docs/model-contract.md (names, ranks, dtypes, metadata);
otherwise it is refused with one clear message.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

from .classes import ClassTable
from .errors import ModelError

log = logging.getLogger("reeffield")

REQUIRED_KEYS = ("reeffield.kind", "reeffield.schema", "reeffield.input_size", "reeffield.license",
                 "reeffield.trained_on")
KIND_KEYS = {
    "depthpose": ("reeffield.window", "reeffield.intrinsics", "reeffield.depth_units"),
    "segment": ("reeffield.classes", "reeffield.patch", "reeffield.overlap"),
}


def models_dir() -> Path:
    """$REEFFIELD_MODELS, else the installed ``reeffield.shipped`` package (models/ in the repo)."""
    env = os.environ.get("REEFFIELD_MODELS")
    if env:
        return Path(env)
    from importlib.resources import files

    try:
        return Path(str(files("reeffield.shipped")))
    except ModuleNotFoundError:  # a source tree used without installing
        return Path(__file__).resolve().parents[1] / "models"


def user_models_dir() -> Path:
    """Where ``reeffield models add`` installs models: $REEFFIELD_USER_MODELS, else
    $XDG_DATA_HOME/reeffield/models (~/.local/share/reeffield/models). Its manifest is read after
    the shipped one; a name in both is the shipped model."""
    env = os.environ.get("REEFFIELD_USER_MODELS")
    if env:
        return Path(env)
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "reeffield" / "models"


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def read_manifest(folder: Path | None = None) -> dict:
    """One folder's manifest; without ``folder``, the shipped (or $REEFFIELD_MODELS) models and the
    user's added ones together, each entry with ``folder`` set to where its file lives."""
    if folder is None:
        merged = {"schema": 1, "models": {}}
        for f in (user_models_dir(), models_dir()):  # the shipped names win
            for name, e in _read_manifest(f)["models"].items():
                merged["models"][name] = {**e, "folder": str(f)}
        return merged
    return _read_manifest(folder)


def _read_manifest(folder: Path) -> dict:
    path = folder / "manifest.json"
    if not path.exists():
        return {"schema": 1, "models": {}}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ModelError(f"model manifest {path} is not valid JSON ({e})", "reinstall reeffield") from None
    data.setdefault("models", {})
    return data


@dataclass(frozen=True)
class ModelInfo:
    """What a model is, read from its graph: kind, input/output names and shapes, metadata."""

    path: Path
    kind: str
    metadata: dict
    inputs: dict  # name -> (dtype, shape)
    outputs: dict
    sha256: str
    manifest: dict = field(default_factory=dict)

    @property
    def input_size(self) -> tuple[int, int]:
        w, h = self.metadata["reeffield.input_size"]
        return int(w), int(h)

    @property
    def window(self) -> int:
        return int(self.metadata["reeffield.window"])

    @property
    def classes(self) -> ClassTable:
        return ClassTable.from_metadata(self.metadata["reeffield.classes"])

    @property
    def depth_units(self) -> str:
        return self.metadata.get("reeffield.depth_units", "relative")

    @property
    def trained_on(self) -> str:
        return str(self.metadata.get("reeffield.trained_on", "not stated"))

    @property
    def domain(self) -> str:
        """What footage the model learnt from: ``synthetic``, ``real`` or ``synthetic+real`` (the
        optional ``reeffield.domain`` key; for a model without it, read from ``trained_on``)."""
        given = self.metadata.get("reeffield.domain")
        if given in ("synthetic", "real", "synthetic+real"):
            return given
        text = self.trained_on.lower()
        synthetic = "synthetic" in text or "reeffield synth" in text
        real = any(w in text for w in ("real", "coralscapes", "kitti", "video", "point labels", ".mp4", ".mov",
                                       "unlabelled"))
        return "synthetic+real" if synthetic and real else ("synthetic" if synthetic else "real")

    @property
    def name(self) -> str:
        return self.path.stem


def _graph_io(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own Fail / InvalidProtobuf types
        raise ModelError(f"{path.name} is not a loadable ONNX model ({str(e).splitlines()[0][:160]})",
                         "re-export it with export/onnx_export.py or reinstall reeffield") from None
    meta = {}
    for k, v in sess.get_modelmeta().custom_metadata_map.items():
        try:
            meta[k] = json.loads(v)
        except json.JSONDecodeError:
            meta[k] = v
    inputs = {i.name: (i.type, list(i.shape)) for i in sess.get_inputs()}
    outputs = {o.name: (o.type, list(o.shape)) for o in sess.get_outputs()}
    return meta, inputs, outputs


def _refuse(path: Path, what: str) -> ModelError:
    return ModelError(f"{path.name} breaks the reeffield model contract: {what}",
                      "export it with export/onnx_export.py (see docs/model-contract.md)")


def _fits(shape: list, expected: list) -> bool:
    """Fixed dims must equal the expected ones; symbolic (named) dims fit anything."""
    return all(not isinstance(s, int) or s == e for s, e in zip(shape, expected))


def check_contract(path: Path, meta: dict, inputs: dict, outputs: dict, expect_kind: str | None) -> str:
    missing = [k for k in REQUIRED_KEYS if k not in meta]
    if missing:
        raise _refuse(path, f"metadata lacks {', '.join(missing)}")
    kind = meta["reeffield.kind"]
    if kind not in KIND_KEYS:
        raise _refuse(path, f"unknown kind '{kind}'")
    if expect_kind and kind != expect_kind:
        raise ModelError(f"{path.name} is a {kind} model, not a {expect_kind} model",
                         f"give a {expect_kind} model for this option")
    if meta["reeffield.schema"] != 1:
        raise _refuse(path, f"schema {meta['reeffield.schema']} (this reeffield reads schema 1)")
    missing = [k for k in KIND_KEYS[kind] if k not in meta]
    if missing:
        raise _refuse(path, f"metadata lacks {', '.join(missing)}")
    if not _whole_numbers(meta["reeffield.input_size"], 2, low=1):
        raise _refuse(path, f"input_size {meta['reeffield.input_size']!r} is not two positive whole numbers [W, H]")
    W, H = (int(v) for v in meta["reeffield.input_size"])

    def need(table, name, dtype, rank, side):
        if name not in table:
            raise _refuse(path, f"no {side} named '{name}' (has {', '.join(table) or 'none'})")
        t, shape = table[name]
        if t != dtype:
            raise _refuse(path, f"{side} '{name}' is {t}, expected {dtype}")
        if len(shape) != rank:
            raise _refuse(path, f"{side} '{name}' has rank {len(shape)}, expected {rank}")
        return shape

    if kind == "depthpose":
        if not _whole_numbers([meta["reeffield.window"]], 1, low=0):
            raise _refuse(path, f"window {meta['reeffield.window']!r} is not a whole number")
        N = int(meta["reeffield.window"])
        if N < 2:
            raise _refuse(path, f"window {N} < 2")
        shape = need(inputs, "frames", "tensor(uint8)", 5, "input")
        if not _fits(shape[1:], [N, H, W, 3]):
            raise _refuse(path, f"input 'frames' is {shape}, expected [B, {N}, {H}, {W}, 3]")
        need(outputs, "depth", "tensor(float)", 4, "output")
        need(outputs, "pose", "tensor(float)", 4, "output")
        if "uncertainty" in outputs:
            need(outputs, "uncertainty", "tensor(float)", 4, "output")
        if meta["reeffield.depth_units"] not in ("relative", "metres"):
            raise _refuse(path, f"depth_units '{meta['reeffield.depth_units']}'")
    else:
        shape = need(inputs, "image", "tensor(uint8)", 4, "input")
        if not _fits(shape[1:], [H, W, 3]):
            raise _refuse(path, f"input 'image' is {shape}, expected [B, {H}, {W}, 3]")
        out = need(outputs, "probs", "tensor(float)", 4, "output")
        C = len(meta["reeffield.classes"])
        if isinstance(out[1], int) and out[1] != C:
            raise _refuse(path, f"'probs' has {out[1]} channels but the class table has {C}")
        if not _whole_numbers(meta["reeffield.patch"], 2, low=1):
            raise _refuse(path, f"patch {meta['reeffield.patch']!r} is not two positive whole numbers [W, H]")
        ov = meta["reeffield.overlap"]
        if isinstance(ov, bool) or not isinstance(ov, (int, float)) or not 0 <= ov < 1:
            raise _refuse(path, f"overlap {ov!r} is not a number in [0, 1)")
        try:
            table = ClassTable.from_metadata(meta["reeffield.classes"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise _refuse(path, f"class table is malformed ({e})") from None
        _check_class_table(path, table)
    return kind


def _whole_numbers(values, n: int, low: int) -> bool:
    """``values`` is a list of ``n`` whole numbers >= ``low`` (JSON ints, not strings or floats)."""
    return (isinstance(values, (list, tuple)) and len(values) == n
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= low for v in values))


def _check_class_table(path: Path, table: ClassTable) -> None:
    """Every class must fit the outputs that carry it: an id 0-255 (a PLY's byte), unique; a
    name of printable ASCII (it goes into the PLY header, a CSV and the report); a colour of three
    bytes."""
    seen = set()
    for c in table:
        if not 0 <= c.id <= 255 or c.id in seen:
            raise _refuse(path, f"class id {c.id} is {'repeated' if c.id in seen else 'outside 0-255'}")
        seen.add(c.id)
        if not c.name or not c.name.isascii() or not c.name.isprintable():
            raise _refuse(path, f"class {c.id}'s name {c.name!r} is not printable ASCII")
        if len(c.color) != 3 or not all(0 <= v <= 255 for v in c.color):
            raise _refuse(path, f"class {c.id}'s colour {list(c.color)} is not three values 0-255")


def resolve(name_or_path: str, kind: str | None = None) -> ModelInfo:
    """A model by manifest name (``depthpose``, ``segment``, ...) or by path, checked."""
    manifest = read_manifest()
    entry = {}
    p = Path(name_or_path)
    if p.suffix == ".onnx" or p.exists():
        path = p
        if not path.exists():
            raise ModelError(f"model file not found: {path}", "check the path")
        # a file that sits in the models folder is checked against its manifest entry too
        for e in manifest["models"].values():
            if e.get("file") == path.name and path.parent.resolve() == Path(e["folder"]).resolve():
                entry = e
    else:
        entry = manifest["models"].get(name_or_path)
        if entry is None:
            known = ", ".join(sorted(manifest["models"])) or "none installed"
            raise ModelError(f"no model named '{name_or_path}'", f"installed models: {known}; or give a .onnx path")
        path = Path(entry["folder"]) / entry["file"]
        if not path.exists():
            raise ModelError(f"model file {path} is missing", "reinstall reeffield (or add the model again)")
    digest = sha256(path)
    if entry and entry.get("sha256") != digest:
        raise ModelError(f"{path.name} fails its sha256 check (the file differs from the one shipped)",
                         "reinstall reeffield, or pass the file by path if you changed it on purpose")
    meta, inputs, outputs = _graph_io(path)
    found = check_contract(path, meta, inputs, outputs, kind)
    return ModelInfo(path, found, meta, inputs, outputs, digest, entry)


def available_providers() -> list[str]:
    import onnxruntime as ort

    return list(ort.get_available_providers())


def int8_path(graph: Path) -> Path:
    """Where a graph's int8 copy sits: ``STEM.int8.onnx`` beside ``STEM.onnx`` (export.onnx_export
    --int8 and export.adapt write it there, ``models add`` looks for it there)."""
    return graph.with_name(graph.stem + ".int8.onnx")


def _int8_sibling(source: Path, meta: dict) -> Path | None:
    """``STEM.int8.onnx`` beside ``source`` when there is one; refused unless it is the same model
    quantised: the same contract and metadata (a stale copy of another model must not be run)."""
    q = int8_path(source)
    if source.name.endswith(".int8.onnx") or not q.is_file():
        return None
    q_meta, q_in, q_out = _graph_io(q)
    check_contract(q, q_meta, q_in, q_out, meta["reeffield.kind"])
    if q_meta != meta:
        raise ModelError(f"{q.name} beside {source.name} is not its int8 copy (their metadata differ)",
                         f"remove {q.name}, or write both again with python -m export.adapt")
    return q


def int8_copy(info: ModelInfo) -> Path | None:
    """The statically quantised copy of a shipped model that its manifest entry keeps
    (``export.onnx_export --int8``: ``int8.kept``, ``int8.file``, ``int8.sha256``), checked like the
    model itself; None when the entry keeps none (a model given by a path outside a models folder,
    one added without a copy beside it, or a kind whose copy was not faster)."""
    q = (info.manifest or {}).get("int8") or {}
    if not q.get("kept") or not q.get("file"):
        return None
    path = Path(info.manifest["folder"]) / q["file"]
    if not path.exists():
        raise ModelError(f"model file {path} is missing", "reinstall reeffield, or run with --fp32")
    if sha256(path) != q.get("sha256"):
        raise ModelError(f"{path.name} fails its sha256 check (the file differs from the one installed)",
                         "reinstall reeffield (or add the model again), or run with --fp32")
    return path


def _providers(device: str) -> list[str]:
    if device not in ("auto", "cpu", "cuda"):
        raise ModelError(f"unknown device '{device}'", "use auto, cpu or cuda")
    if device in ("auto", "cuda") and "CUDAExecutionProvider" in available_providers():
        return ["CUDAExecutionProvider", "CPUExecutionProvider"]
    return ["CPUExecutionProvider"]


def session_graph(info: ModelInfo, device: str = "auto", int8: bool = False) -> tuple[Path, str]:
    """The graph a session of ``info`` runs and its precision (``"fp32"`` or ``"int8"``): with
    ``int8``, the model's int8 copy where it has one and the session runs on the CPU (on a GPU the
    float graph is the fast one), otherwise the model's own file."""
    if int8 and _providers(device) == ["CPUExecutionProvider"]:
        q = int8_copy(info)
        if q is not None:
            return q, "int8"
    return info.path, "fp32"


def create_session(info: ModelInfo, device: str = "auto", threads: int | None = None, int8: bool = False):
    """The one place sessions are made. device: auto (CUDA when onnxruntime has it), cpu, cuda;
    ``int8``: on the CPU, run the model's int8 copy where it ships one (:func:`session_graph`).
    Warns when CUDA was asked for but the session runs on the CPU."""
    import onnxruntime as ort

    providers = _providers(device)
    have = available_providers()
    graph, _ = session_graph(info, device, int8)
    so = ort.SessionOptions()
    so.log_severity_level = 3
    so.intra_op_num_threads = threads or os.cpu_count() or 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # onnxruntime's pool threads otherwise spin for a while after each call, taking a core from
    # the numba fusion and numpy refinement that run between calls (docs/decisions.md, "Code
    # comments' figures")
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    sess = ort.InferenceSession(str(graph), so, providers=providers)
    if device == "cuda" and "CUDAExecutionProvider" not in sess.get_providers():
        warnings.warn(f"CUDA was asked for but {info.path.name} runs on the CPU "
                      f"(onnxruntime providers: {', '.join(have)}); install onnxruntime-gpu instead of onnxruntime",
                      RuntimeWarning, stacklevel=2)
    return sess


def add_model(source: Path, name: str | None = None, force: bool = False, folder: Path | None = None) -> dict:
    """Install an ONNX model that honours the contract into the user's model folder: the file
    copied beside its manifest entry (sha256, bytes, kind, the contract's metadata with its licence
    and class table, where it came from). Returns the entry. Refuses a name already taken (by a
    shipped model always, by an added one without ``force``). An int8 copy beside the source
    (``STEM.int8.onnx``, as ``python -m export.adapt`` writes one) is installed with it, named with
    its sha256 in the entry, once it honours the same contract with the same metadata."""
    import shutil

    source = Path(source)
    if not source.is_file():
        raise ModelError(f"model file not found: {source}", "give the .onnx file written by python -m export.convert")
    meta, inputs, outputs = _graph_io(source)
    kind = check_contract(source, meta, inputs, outputs, None)
    name = name or source.stem
    if not name.replace("-", "").replace("_", "").replace(".", "").isalnum():
        raise ModelError(f"model name '{name}' has characters other than letters, digits, '-', '_' and '.'",
                         "give --name with a plain name")
    folder = Path(folder or user_models_dir())
    if name in _read_manifest(models_dir())["models"]:
        raise ModelError(f"'{name}' is the name of a shipped model", "give the added model another --name")
    manifest = _read_manifest(folder)
    if name in manifest["models"] and not force:
        raise ModelError(f"a model named '{name}' is already added ({folder})", "pass --force to replace it, or --name")
    from .io.atomic import atomic_path, write_text_atomic

    copy = _int8_sibling(source, meta)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        target = folder / f"{name}.onnx"
        if copy is not None:
            with atomic_path(folder / f"{name}.int8.onnx") as tmp:
                shutil.copyfile(copy, tmp)
                int8 = {"kept": True, "file": f"{name}.int8.onnx", "sha256": sha256(tmp), "added_from": str(copy.resolve())}
        with atomic_path(target) as tmp:  # renamed onto target only once copied whole
            shutil.copyfile(source, tmp)
            entry = {"file": target.name, "sha256": sha256(tmp), "bytes": tmp.stat().st_size, "kind": kind,
                     "contract": {k: meta[k] for k in (*REQUIRED_KEYS, *KIND_KEYS[kind]) if k in meta},
                     "license": meta["reeffield.license"], "trained_on": meta["reeffield.trained_on"],
                     "added_from": str(source.resolve())}
            if kind == "segment":
                entry["classes"] = meta["reeffield.classes"]
            if copy is not None:
                entry["int8"] = int8
        manifest["models"][name] = entry
        write_text_atomic(folder / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    except OSError as e:
        raise ModelError(f"cannot install into {folder} ({e.strerror or e})",
                         "set REEFFIELD_USER_MODELS to a writable folder") from None
    return {**entry, "folder": str(folder)}
