"""A survey, not a dive: many recordings mapped one after another into ``SURVEY/<dive>/``, with the
survey's own tables (issue 36, local engine).

- **Recordings from files.** A GoPro splits a recording into chapters of ~4 GB: GX01NNNN.MP4,
  GX02NNNN.MP4, … (HERO6 and later; GH for HEVC-less AVC modes) or GOPRNNNN.MP4, GP01NNNN.MP4, …
  (older cameras) are chapters 1, 2, … of recording NNNN. Files named otherwise are grouped by
  their containers' creation times (a file that starts where another of the same format ended, within
  2 s, continues it), and are one recording each where those say nothing. A ``dives.csv``
  (``dive,files[,site,transect,date,scale]``, files separated by ``;``) overrides the grouping and
  adds the survey's labels.
- **One failed dive never stops the others**: its error is recorded in the survey's tables.
- **Done is done.** A mapped dive leaves ``reef.batch.json`` with a key over its inputs' content
  (size and sha256 of each file's head, middle and tail), the models' sha256 and the configuration;
  a re-run with the same key skips it. A dive killed mid-map has no marker (the marker is written
  after the map's outputs are committed), so a killed batch redoes exactly the dives it had not
  finished.
- **The survey's tables**: ``survey.cover.csv`` (long format: one row per dive and class, GCRMN
  style), ``survey.dives.csv`` (one row per dive: status, frames, time, units, scale and levelling
  sources, warnings), ``survey.report.html`` (each dive's report linked, cover by group across dives).
"""

from __future__ import annotations

import csv
import html
import io
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

from .errors import InputError

VIDEO_SUFFIXES = {".mp4", ".mov", ".m4v", ".avi", ".mkv"}
_NEW = re.compile(r"^(G[XHL])(\d{2})(\d{4})$", re.I)  # GX01NNNN: chapter 01 of recording NNNN
_OLD_FIRST = re.compile(r"^GOPR(\d{4})$", re.I)  # GOPRNNNN: chapter 1 of NNNN
_OLD_NEXT = re.compile(r"^GP(\d{2})(\d{4})$", re.I)  # GP01NNNN: chapter 2 of NNNN


@dataclass
class DiveSpec:
    """One recording of the survey: its name (the output folder), its chapter files in order, and
    the labels the survey's tables carry."""

    name: str
    files: list[Path]
    site: str = ""
    transect: str = ""
    date: str = ""
    scale: float | None = None


def _chapter_key(path: Path) -> tuple[str, int] | None:
    """(recording id, chapter number) of a GoPro file name, None for another name."""
    stem = path.stem
    m = _NEW.match(stem)
    if m:
        return f"{m.group(1).upper()}{m.group(3)}", int(m.group(2))
    m = _OLD_FIRST.match(stem)
    if m:
        return f"GOPR{m.group(1)}", 1
    m = _OLD_NEXT.match(stem)
    if m:
        return f"GOPR{m.group(2)}", int(m.group(1)) + 1
    return None


def find_videos(inputs: list[Path]) -> list[Path]:
    """The video files among ``inputs`` (files, or folders searched one level deep), sorted."""
    out: list[Path] = []
    for p in inputs:
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in VIDEO_SUFFIXES and q.is_file())
        elif p.is_file():
            out.append(p)
        else:
            raise InputError(f"{p} is neither a file nor a folder", "give video files or folders of them")
    if not out:
        raise InputError("no video files among the inputs", f"give files or folders with {', '.join(sorted(VIDEO_SUFFIXES))}")
    return sorted(set(out), key=lambda q: (str(q.parent), q.name))


CHAIN_GAP_S = 2.0  # a file that starts within this of where another ended continues its recording


def recording_span(path: Path) -> tuple[float, float, tuple] | None:
    """(start, end, format) of a video whose container says when it was made: start the creation
    time (Unix seconds; a GoPro writes its clock there, at the recording's start), end = start + its
    duration, format (width, height, fps). None where the container has no (set) creation time or
    cannot be read."""
    from .video import creation_time

    try:
        import av
    except ImportError:  # pragma: no cover - PyAV is a dependency
        return None
    try:
        with av.open(str(path)) as c:
            stamp = c.metadata.get("creation_time") or ""
            v = c.streams.video[0]
            fps = float(v.average_rate or 0)
            duration = (v.frames / fps) if v.frames and fps else (c.duration or 0) / 1e6
            fmt = (v.codec_context.width, v.codec_context.height, round(fps, 2))
    except (av.FFmpegError, OSError, ValueError, IndexError):
        return None
    start = creation_time(stamp)
    if start is None or duration <= 0:
        return None
    return start.timestamp(), start.timestamp() + duration, fmt


def chain_by_time(files: list[Path], gap_s: float = CHAIN_GAP_S) -> list[list[Path]]:
    """``files`` (of one folder) grouped into recordings by their creation times: a file of the same
    format that starts within ``gap_s`` of where the previous one ended continues it (how a camera
    that names its chapters otherwise, or files renamed after download, still split one
    recording). Files without a creation time stay alone. Groups in the order of their first file."""
    spans = {f: recording_span(f) for f in files}
    timed = sorted((f for f in files if spans[f]), key=lambda f: spans[f][0])
    groups: list[list[Path]] = [[f] for f in files if not spans[f]]
    for f in timed:
        prev = groups[-1][-1] if groups and spans.get(groups[-1][-1]) else None
        if prev is not None and spans[prev][2] == spans[f][2] and abs(spans[f][0] - spans[prev][1]) <= gap_s:
            groups[-1].append(f)
        else:
            groups.append([f])
    return sorted(groups, key=lambda g: g[0].name)


def group_recordings(files: list[Path]) -> list[DiveSpec]:
    """Chapters grouped into recordings by GoPro's naming (GX01NNNN, GX02NNNN, ...); other files by
    their creation times (:func:`chain_by_time`), alone where those say nothing. Dive names are the
    recording ids (``GX0042``) or the first file's stem, made unique."""
    groups: dict[tuple[str, str], list[tuple[int, Path]]] = {}
    others: dict[str, list[Path]] = {}
    for f in files:
        key = _chapter_key(f)
        if key is None:
            others.setdefault(str(f.parent), []).append(f)
            continue
        groups.setdefault((str(f.parent), key[0]), []).append((key[1], f))
    for folder, fs in others.items():
        for chain in chain_by_time(fs):
            groups.setdefault((folder, chain[0].stem), []).extend(enumerate(chain, 1))
    dives, seen = [], set()
    for (_, rec), chapters in sorted(groups.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        numbers = [c for c, _ in chapters]
        if len(set(numbers)) != len(numbers):
            raise InputError(f"recording {rec} has the same chapter twice: {', '.join(p.name for _, p in chapters)}",
                             "give each chapter once, or name the dives in a --dives table")
        name = rec
        while name in seen:
            name += "_"
        seen.add(name)
        dives.append(DiveSpec(name, [p for _, p in sorted(chapters)]))
    return dives


def read_dives_table(path: Path) -> list[DiveSpec]:
    """A ``dives.csv``: ``dive,files[,site,transect,date,scale]``; files relative to the table,
    separated by ``;`` in chapter order."""
    try:
        rows = list(csv.DictReader(io.StringIO(path.read_text(encoding="utf-8-sig"))))
    except FileNotFoundError:
        raise InputError(f"dives table not found: {path}", "check the path") from None
    except UnicodeDecodeError:
        raise InputError(f"{path} is not a text table", "give a CSV with columns dive,files") from None
    if not rows or not {"dive", "files"} <= set(rows[0]):
        raise InputError(f"{path} needs the columns dive and files", "e.g. dive,files,site\nT1,GX010042.MP4;GX020042.MP4,North")
    dives, names = [], set()
    for k, row in enumerate(rows, start=2):
        name = (row.get("dive") or "").strip()
        if not name or not re.fullmatch(r"[\w.-]+", name) or name in names:
            raise InputError(f"{path} line {k}: dive name '{name}' is empty, repeated or not a folder name",
                             "use letters, digits, '.', '-' and '_', each name once")
        names.add(name)
        files = [path.parent / f.strip() for f in (row.get("files") or "").split(";") if f.strip()]
        if not files:
            raise InputError(f"{path} line {k}: dive {name} has no files", "list its chapter files, separated by ;")
        scale = (row.get("scale") or "").strip()
        try:
            value = float(scale) if scale else None
        except ValueError:
            raise InputError(f"{path} line {k}: scale '{scale}' is not a number", "give a factor, e.g. 0.92") from None
        dives.append(DiveSpec(name, files, (row.get("site") or "").strip(), (row.get("transect") or "").strip(),
                              (row.get("date") or "").strip(), value))
    return dives


@dataclass
class DiveResult:
    """What the batch learnt of one dive: ``status`` done (mapped now), skipped (done before, same
    key) or failed (``error``); the run record's facts where it was mapped."""

    spec: DiveSpec
    status: str
    error: str = ""
    record: dict = field(default_factory=dict)


def cover_rows(results: list[DiveResult]) -> list[dict]:
    """survey.cover.csv's rows: one per dive and class of its cover (long format)."""
    out = []
    for r in results:
        if not r.record:
            continue
        units = r.record.get("units", "")
        for c in r.record.get("cover", []):
            out.append({"dive": r.spec.name, "site": r.spec.site, "transect": r.spec.transect, "date": r.spec.date,
                        "class_id": c["id"], "class": c["name"], "group": c["group"], "cells": c["cells"],
                        "area": round(c["area"], 6), "area_units": "m2" if units == "metres" else "model units2",
                        "percent": round(c["percent"], 4)})
    return out


def dive_rows(results: list[DiveResult]) -> list[dict]:
    """survey.dives.csv's rows: one per dive."""
    out = []
    for r in results:
        rec = r.record
        out.append({"dive": r.spec.name, "files": ";".join(f.name for f in r.spec.files), "site": r.spec.site,
                    "transect": r.spec.transect, "date": r.spec.date, "status": r.status, "error": r.error,
                    "frames_with_pose": rec.get("frames", {}).get("with_pose", ""),
                    "video_s": round(rec.get("video", {}).get("window_s", 0.0), 2) if rec else "",
                    "wall_s": round(rec.get("wall_s", 0.0), 2) if rec else "",
                    "realtime_factor": round(rec["realtime_factor"], 3) if rec.get("realtime_factor") else "",
                    "units": rec.get("units", ""), "scale_source": (rec.get("scale") or {}).get("source") or "",
                    "levelling": (rec.get("levelling") or {}).get("source", ""),
                    "warnings": len(rec.get("warnings", []))})
    return out


def table_text(rows: list[dict], columns: list[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, columns, lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow(row)
    return buf.getvalue()


COVER_COLUMNS = ["dive", "site", "transect", "date", "class_id", "class", "group", "cells", "area", "area_units",
                 "percent"]
DIVE_COLUMNS = ["dive", "files", "site", "transect", "date", "status", "error", "frames_with_pose", "video_s",
                "wall_s", "realtime_factor", "units", "scale_source", "levelling", "warnings"]


def survey_html(results: list[DiveResult], group_colors: dict[str, str]) -> str:
    """The survey's page: a row per dive (status, link to its report) and its cover by group as a
    stacked bar."""
    rows = []
    for r in results:
        name = html.escape(r.spec.name)
        link = f'<a href="{name}/reef.report.html">{name}</a>' if r.record else name
        groups = r.record.get("cover_groups", {}) if r.record else {}
        bar = "".join(f'<span title="{html.escape(g)} {p:.1f}%" style="display:inline-block;height:14px;'
                      f'width:{3 * p:.1f}px;background:{group_colors.get(g, "#888")}"></span>'
                      for g, p in groups.items() if p > 0)
        status = html.escape(r.status + (f": {r.error}" if r.error else ""))
        rows.append(f"<tr><td>{link}</td><td>{html.escape(r.spec.site)}</td><td>{html.escape(r.spec.date)}</td>"
                    f"<td>{status}</td><td style='white-space:nowrap'>{bar}</td></tr>")
    legend = " ".join(f'<span style="display:inline-block;width:12px;height:12px;background:{c}"></span> '
                      f"{html.escape(g)}" for g, c in group_colors.items())
    done = sum(r.status != "failed" for r in results)
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>reeffield survey</title>
<style>body {{ font-family: system-ui, sans-serif; margin: 2em; }} table {{ border-collapse: collapse; }}
td, th {{ border: 1px solid #ccc; padding: 3px 8px; text-align: left; }}</style></head><body>
<h1>Survey: {len(results)} dives, {done} mapped</h1>
<p>Cover by group of each dive's mapped area (300 px = 100%). {legend}</p>
<table><tr><th>dive</th><th>site</th><th>date</th><th>status</th><th>cover by group</th></tr>
{"".join(rows)}</table>
<p>Tables: survey.cover.csv (one row per dive and class), survey.dives.csv (one row per dive).</p>
</body></html>
"""


MARKER = "reef.batch.json"


def _marker(folder: Path) -> dict:
    try:
        return json.loads((folder / MARKER).read_text())
    except (FileNotFoundError, ValueError):
        return {}


def map_dive(spec: DiveSpec, folder: Path, cfg, models: list[str], force: bool, progress=None,
             checkpoint_every_s: float | None = None) -> DiveResult:
    """Map one dive of the batch into ``folder`` unless it is done with the same key. The marker
    says ``started`` before the map and ``done`` after its outputs are committed: a dive this batch
    started and did not finish is redone (with ``checkpoint_every_s``, from its last checkpoint:
    reeffield.pipeline.run); outputs of another configuration (a different key) or of no batch are
    only replaced with ``force``."""
    from .errors import OutputError
    from .io.atomic import write_text_atomic
    from .pipeline import map_key, run

    missing = [str(f) for f in spec.files if not f.is_file()]
    if missing:
        raise InputError(f"{spec.name}: not found: {', '.join(missing)}", "check the paths in the dives table")
    # threads and device change how fast, not what: a dive mapped on a laptop is done on the cluster too
    key = map_key(cfg, spec.files, models)
    mark = _marker(folder)
    if mark.get("key") == key and mark.get("status") == "done" and (folder / "reef.run.json").is_file():
        return DiveResult(spec, "skipped", record=json.loads((folder / "reef.run.json").read_text()))
    ours = mark.get("key") == key  # started by a batch with these inputs and settings, not finished
    if not force and not ours and (folder / "reef.ply").exists():
        raise OutputError(f"{folder} holds a map made otherwise (other inputs, models or settings)",
                          "pass --force to map it again, or choose another --out")
    folder.mkdir(parents=True, exist_ok=True)
    files = [str(f) for f in spec.files]
    write_text_atomic(folder / MARKER, json.dumps({"key": key, "status": "started", "files": files}, indent=1))
    result = run(cfg, list(spec.files), folder / "reef.ply", force=True, progress=progress,
                 checkpoint_every_s=checkpoint_every_s)
    write_text_atomic(folder / MARKER, json.dumps({"key": key, "status": "done", "files": files}, indent=1))
    return DiveResult(spec, "done", record=result.record.to_dict())


def write_tables(out: Path, results: list[DiveResult]) -> None:
    """survey.cover.csv, survey.dives.csv and survey.report.html (each atomically)."""
    from .io.atomic import write_text_atomic
    from .io.report import GROUP_COLORS

    write_text_atomic(out / "survey.cover.csv", table_text(cover_rows(results), COVER_COLUMNS))
    write_text_atomic(out / "survey.dives.csv", table_text(dive_rows(results), DIVE_COLUMNS))
    write_text_atomic(out / "survey.report.html", survey_html(results, GROUP_COLORS))


def attempt_dive(spec: DiveSpec, folder: Path, cfg, models: list[str], force: bool, progress=None,
                 checkpoint_every_s: float | None = None) -> DiveResult:
    """:func:`map_dive`, its failure returned as a result instead of raised (one dive never stops
    the others; a Ray task returns it the same way)."""
    from dataclasses import replace

    from .errors import ReeffieldError

    dive_cfg = replace(cfg, scale=replace(cfg.scale, factor=spec.scale)) if spec.scale else cfg
    try:
        return map_dive(spec, folder, dive_cfg, models, force, progress, checkpoint_every_s)
    except ReeffieldError as e:
        return DiveResult(spec, "failed", error=str(e))
    except (KeyboardInterrupt, SystemExit, MemoryError):
        raise
    except Exception as e:  # noqa: BLE001 - a bug met on one dive must not lose the survey
        return DiveResult(spec, "failed", error=f"{type(e).__name__}: {e}")


def run_batch(dives: list[DiveSpec], out: Path, cfg, force: bool = False, on_dive=None, progress=None,
              engine: str = "local", address: str | None = None, cpus_per_dive: int = 1,
              checkpoint_every_s: float | None = None) -> list[DiveResult]:
    """Map every dive into ``out/<dive>/``, one failure never stopping the others, and write the
    survey's tables after each dive (a killed batch keeps those of the dives before).

    ``engine`` local: one dive after another in this process (``on_dive(k, n, spec)`` before each,
    ``progress`` the map's bars). ``engine`` ray: each dive a Ray task (``address``: a running
    cluster; None starts a local one) asking ``cpus_per_dive`` CPUs (and a GPU when the config's
    device is cuda), retried once if its worker dies; ``out`` must be a path every worker sees.
    ``on_dive`` is then called as each dive finishes, and ``progress`` gets each running dive's
    bars as ``<dive>: <stage>``. The outputs and tables are the same.
    ``checkpoint_every_s``: each map resumable (a killed batch continues the dive it was mapping
    from that dive's last checkpoint instead of its start)."""
    from .io.atomic import OutputLock
    from .pipeline import model_digests

    if engine not in ("local", "ray"):
        raise InputError(f"unknown engine '{engine}'", "use --engine local or --engine ray")
    if not dives:
        raise InputError("no dives to map", "give video files or folders, or a dives table with rows")
    out.mkdir(parents=True, exist_ok=True)
    models = model_digests(cfg)
    lock = OutputLock(out / "survey.cover.csv")
    lock.acquire()  # a second batch into the same survey is refused
    try:
        if engine == "ray":
            results = _run_on_ray(dives, out, cfg, models, force, on_dive, address, cpus_per_dive, checkpoint_every_s,
                                  progress)
        else:
            results = []
            for k, spec in enumerate(dives):
                if on_dive:
                    on_dive(k, len(dives), spec)
                results.append(attempt_dive(spec, out / spec.name, cfg, models, force, progress, checkpoint_every_s))
                write_tables(out, results)
    finally:
        lock.release()
    return results


PROGRESS_FILE = ".batch-progress.json"  # a Ray task's map progress, in its dive's folder


class ProgressFile:
    """A map's progress callback ``(stage, done, total)`` that a Ray task carries (it pickles): the
    stages' latest counts, written atomically to ``path`` at most every ``every_s`` seconds and
    when a stage completes, for the driver to read (:func:`read_progress`). The workers see the
    survey's folder already (outputs go there), so no actor or port is needed."""

    def __init__(self, path: Path, every_s: float = 0.5):
        self.path, self.every_s = Path(path), every_s
        self.stages: dict[str, list] = {}
        self._last = 0.0

    def __call__(self, stage: str, done: int, total: int | None) -> None:
        import time

        self.stages[stage] = [done, total]
        now = time.monotonic()
        if now - self._last >= self.every_s or (total is not None and done >= total):
            from .errors import ReeffieldError
            from .io.atomic import write_text_atomic

            self._last = now
            try:
                write_text_atomic(self.path, json.dumps(self.stages))
            except (OSError, ReeffieldError):  # a bar that cannot be shown must not fail the map
                pass


def read_progress(path: Path) -> dict[str, tuple[int, int | None]]:
    """The stages a :class:`ProgressFile` last wrote (nothing where it has not written yet)."""
    try:
        return {k: (int(v[0]), None if v[1] is None else int(v[1])) for k, v in json.loads(path.read_text()).items()}
    except (FileNotFoundError, ValueError, TypeError, IndexError):
        return {}


def _run_on_ray(dives, out: Path, cfg, models, force, on_dive, address, cpus_per_dive,
                checkpoint_every_s=None, progress=None) -> list[DiveResult]:
    """The dives as Ray tasks; results in the dives' order, tables rewritten as each one lands.
    ``progress``: each running dive's map bars, as ``<dive>: <stage>``, read from the file its task
    writes (:class:`ProgressFile`)."""
    from dataclasses import replace

    try:
        import ray
    except ImportError:
        raise InputError("the Ray engine needs Ray", "pip install 'reeffield[ray]' (or pip install ray)") from None
    if not ray.is_initialized():
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise InputError(f"cannot reach the Ray cluster at {address or 'a new local cluster'} ({e})",
                             "start one with `ray start --head`, or give its --address") from None
    # each map uses the CPUs its task asked for: its networks split them, its fusion too
    task_cfg = replace(cfg, threads=cpus_per_dive)
    gpus = 1 if cfg.device == "cuda" else 0
    remote = ray.remote(num_cpus=cpus_per_dive, num_gpus=gpus, max_retries=1)(attempt_dive)
    files = {k: out / spec.name / PROGRESS_FILE for k, spec in enumerate(dives)}
    pending = {remote.remote(spec, out / spec.name, task_cfg, models, force,
                             ProgressFile(files[k]) if progress else None, checkpoint_every_s): k
               for k, spec in enumerate(dives)}
    done: dict[int, DiveResult] = {}
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.5 if progress else None)
        if progress:
            for k in sorted(pending.values()):
                for stage, (n, total) in read_progress(files[k]).items():
                    progress(f"{dives[k].name}: {stage}", n, total)
        for ref in ready:
            k = pending.pop(ref)
            if progress:  # the dive's last counts; then its bars go (its line says it finished), and its file
                for stage, (n, total) in read_progress(files[k]).items():
                    progress(f"{dives[k].name}: {stage}", n, total)
                if hasattr(progress, "drop"):
                    progress.drop(f"{dives[k].name}: ")
            files[k].unlink(missing_ok=True)
            try:
                done[k] = ray.get(ref)
            except Exception as e:  # noqa: BLE001 - a worker lost twice: that dive failed, the others go on
                done[k] = DiveResult(dives[k], "failed", error=f"Ray task failed: {type(e).__name__}: {e}")
            if on_dive:
                on_dive(len(done) - 1, len(dives), dives[k])
            write_tables(out, [done[i] for i in sorted(done)])
    return [done[k] for k in range(len(dives))]
