"""The cached stage runner.

A stage's key is a hash of its name and version, its config section (the options that change results),
the contents of the input files it reads directly, the code it runs (pipeline/codehash.py: the source of
its first-party modules without docstrings and comments) and its upstream stages' keys. `run` executes a
stage only when its key changed or one of its outputs is missing. A stage writes into a staging folder; the
manifest is written last, then the folder is renamed into place, so a run killed at any moment never leaves
a stage that looks complete.
"""

from __future__ import annotations

import csv
import io
import logging
import os
import shutil
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .artifacts import MANIFEST, SUMMARY, read_manifest
from .atomic import swap_folder, write_json_atomic, write_text_atomic
from .codehash import CodeHasher
from .config import config_key_dict
from .errors import InputError, PipelineError, StageError, missing_file, stage_failure
from .executor import make_executor, map_with_progress
from .hashing import FileHasher, sha256_file, sha256_json
from .project import Project

log = logging.getLogger("pipeline")

WORK_MARKER = ".filmtri-work"


@dataclass(frozen=True)
class Stage:
    """A registered stage: its config class, upstream stages, the input files it reads, and its function."""

    name: str
    config: type
    upstream: tuple[str, ...]
    run: Callable[["StageContext"], dict]
    inputs: Callable[[Project, Any], dict[str, Path]]
    version: str = "1"  # bumped by hand for deliberate output-format changes
    description: str = ""
    validate: Callable[[Project, Any], None] | None = None  # reads inputs in memory, raises InputError
    # the first-party modules the stage runs (the modules they import are followed); empty: run's module
    code: tuple[str, ...] = ()
    # the outputs of an upstream stage this stage reads: {upstream: (file, ...)}; an upstream not named here is
    # read whole. The key holds the content digests of exactly these files, so an upstream that reruns with
    # these files unchanged leaves this stage fresh (adding a GCP measurement does not rerun the matching).
    reads: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def code_roots(self) -> tuple[str, ...]:
        """The modules whose code (and imports) go into the key."""
        return self.code or (self.run.__module__,)


class StageContext:
    """What a running stage sees: its config, the upstream folders, an output folder, the executor."""

    def __init__(self, project: Project, stage: Stage, conf, out_dir: Path, upstream: dict[str, Path],
                 executor_factory: Callable[[], Any], quiet: bool = False):
        self.project = project
        self.stage = stage
        self.conf = conf
        self.out_dir = out_dir
        self.upstream = upstream
        self._executor_factory = executor_factory
        self._executor = None
        self.quiet = quiet
        self.log = logging.getLogger(f"pipeline.{stage.name}")

    # ------------------------------------------------------------------ inputs
    def upstream_dir(self, stage: str) -> Path:
        """Folder of a fresh upstream stage's outputs."""
        if stage not in self.upstream:
            raise StageError(f"stage {self.stage.name!r} did not declare {stage!r} as upstream")
        return self.upstream[stage]

    # ------------------------------------------------------------------ outputs
    def path(self, name: str) -> Path:
        """Path of an output file inside the stage's (staging) folder; subfolders are created."""
        p = self.out_dir / name
        p.parent.mkdir(parents=True, exist_ok=True)
        return p

    def write_json(self, name: str, value) -> Path:
        """Write a JSON output."""
        p = self.path(name)
        write_json_atomic(p, value)
        return p

    def write_text(self, name: str, text: str) -> Path:
        """Write a text output."""
        p = self.path(name)
        write_text_atomic(p, text)
        return p

    def write_csv(self, name: str, header: list[str], rows: Iterable[Iterable], comment: str = "") -> Path:
        """Write a CSV output (floats with full precision), after `comment` lines starting with '# '."""
        buf = io.StringIO()
        for line in comment.splitlines():
            buf.write(f"# {line}\n")
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(header)
        for row in rows:
            w.writerow([repr(float(v)) if isinstance(v, float) else v for v in row])
        return self.write_text(name, buf.getvalue())

    # ------------------------------------------------------------------ parallel work
    @property
    def executor(self):
        """The project's executor (created on first use)."""
        if self._executor is None:
            self._executor = self._executor_factory()
        return self._executor

    def map(self, fn: Callable, items: Iterable, desc: str) -> list:
        """fn(item) for every item through the executor, in order, with a progress bar."""
        return map_with_progress(self.executor, fn, items, f"{self.stage.name}: {desc}", self.quiet)

    def close(self) -> None:
        """Shut the executor down."""
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None


@dataclass
class StageState:
    """Whether a stage is fresh, stale or missing, and why."""

    name: str
    state: str  # "fresh" | "stale" | "missing"
    reasons: list[str] = field(default_factory=list)
    key: str = ""
    manifest: dict | None = None


def _changes(old: dict, new: dict, added: str, removed: str, changed: str) -> list[str]:
    """The reasons a dict of digests (inputs, code) differs from the manifest's, each key in its template."""
    out = []
    for k in sorted(set(old) | set(new)):
        if k not in old:
            out.append(added.format(k))
        elif k not in new:
            out.append(removed.format(k))
        elif old[k] != new[k]:
            out.append(changed.format(k))
    return out


def _ours(p: Path) -> bool:
    """A file or folder the pipeline itself puts into a work folder."""
    return p.name in (".file-hashes.json", WORK_MARKER) or (p.name.startswith(".") and (
        ".partial-" in p.name or ".old-" in p.name or p.name.endswith(".tmp")))


class ProjectLock:
    """One pipeline command at a time per work folder: an exclusive flock on `<work_dir>.lock` (a sibling of
    the folder, so that clean may delete the folder). The kernel drops the lock when its process dies, so a
    stale lock of a killed run is simply taken over. A second command waits (saying who holds the lock) or,
    with wait False, stops with a PipelineError naming the holder."""

    def __init__(self, work_dir: Path, command: str, wait: bool = True, quiet: bool = False):
        self.path = Path(work_dir).with_name(Path(work_dir).name + ".lock")
        self.command, self.wait, self.quiet = command, wait, quiet
        self._f = None

    def __enter__(self):
        import fcntl

        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            f = open(self.path, "a+")
        except PermissionError:
            raise InputError("cannot create or open the work folder's lock file for writing (permission denied); "
                             "set [project] work_dir to a folder you can write", self.path) from None
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            if not self.wait:
                f.close()
                raise PipelineError(f"{self.path.parent}: the work folder is in use by {holder}; wait for it to "
                                    f"finish (a killed process frees it at once)") from None
            log.warning("waiting for the work folder, in use by %s", holder)
            fcntl.flock(f, fcntl.LOCK_EX)
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()} ({self.command}, since {time.strftime('%Y-%m-%d %H:%M:%S')})\n")
        f.flush()
        self._f = f
        return self

    def __exit__(self, *exc):
        import fcntl

        if self._f is not None:
            self._f.seek(0)
            self._f.truncate()
            fcntl.flock(self._f, fcntl.LOCK_UN)
            self._f.close()
            self._f = None


class Runner:
    """Computes keys, reports status and runs stages of one project."""

    def __init__(self, project: Project, stages: list[Stage], quiet: bool = False, code_root: Path | None = None,
                 wait_for_lock: bool = True):
        self.project = project
        self.wait_for_lock = wait_for_lock
        self.stages = stages
        self.by_name = {s.name: s for s in stages}
        self.quiet = quiet
        self.hasher = FileHasher(project.hash_cache_path())
        self.code = CodeHasher(code_root)

    # ------------------------------------------------------------------ keys and status
    def _upstream_digest(self, stage: Stage, upstream: str, states: dict[str, StageState]) -> str:
        """What the key holds of an upstream stage: the digest of the outputs this stage reads when the upstream
        is fresh; else "pending" with the upstream's new key (the stage is then stale until the upstream ran)."""
        st = states.get(upstream)
        if st is None or st.state != "fresh" or st.manifest is None:
            return f"pending {st.key if st is not None else ''}"
        outputs = st.manifest.get("outputs", {})
        names = stage.reads.get(upstream)
        chosen = sorted(outputs) if names is None else sorted(names)
        return sha256_json({n: outputs[n]["sha256"] if n in outputs else None for n in chosen})

    def _input_hashes(self, stage: Stage) -> dict[str, str]:
        """The content hashes of the input files a stage reads (from the hash cache when unchanged)."""
        conf = self.project.stage_conf(stage.name, stage.config)
        inputs = {}
        for name, p in sorted(stage.inputs(self.project, conf).items()):
            if not Path(p).is_file():
                raise missing_file(p)
            inputs[name] = self.hasher(Path(p))
        return inputs

    def _components(self, stage: Stage, states: dict[str, StageState]) -> dict:
        conf = self.project.stage_conf(stage.name, stage.config)
        inputs = self._input_hashes(stage)
        return {"stage": stage.name, "version": stage.version, "config": config_key_dict(conf),
                "inputs": inputs, "code": self.code.closure(stage.code_roots()),
                "upstream": {u: self._upstream_digest(stage, u, states) for u in stage.upstream}}

    def key(self, stage: Stage, states: dict[str, StageState]) -> tuple[str, dict]:
        """(key, components) of a stage, given the states of the stages before it."""
        comp = self._components(stage, states)
        return sha256_json(comp), comp

    def _read_manifest(self, stage: str) -> dict | None:
        return read_manifest(self.project.stage_dir(stage))

    def _output_changed(self, p: Path, info: dict, verify: bool) -> bool:
        """Whether an output differs from what its manifest recorded: the size always; the content (sha256)
        with `verify`, or when the file's mtime or inode moved (an edit, or a copied work folder)."""
        st = p.stat()
        if st.st_size != info["size"]:
            return True
        moved = info.get("mtime_ns") != st.st_mtime_ns or info.get("inode") != st.st_ino
        if verify or moved:
            return sha256_file(p) != info["sha256"]
        return False

    def state(self, stage: Stage, key: str, comp: dict, states: dict[str, StageState],
              verify: bool = False) -> StageState:
        """The state of one stage given its freshly computed key (outputs compared by content with verify)."""
        m = self._read_manifest(stage.name)
        if m is None:
            return StageState(stage.name, "missing", ["never run (no manifest)"], key)
        reasons = []
        for name, info in m.get("outputs", {}).items():
            p = self.project.stage_dir(stage.name) / name
            if not p.is_file():
                reasons.append(f"output {name} is missing")
            elif self._output_changed(p, info, verify):
                reasons.append(f"output {name} was modified")
        if m.get("key") != key:
            old = m.get("components", {})
            if old.get("version") != comp["version"]:
                reasons.append(f"stage version {old.get('version')} -> {comp['version']}")
            oc, nc = old.get("config", {}), comp["config"]
            for k in sorted(set(oc) | set(nc)):
                if oc.get(k) != nc.get(k):
                    reasons.append(f"option {k}: {oc.get(k)!r} -> {nc.get(k)!r}")
            reasons += _changes(old.get("inputs", {}), comp["inputs"], "new input {}", "input {} removed",
                                "input {} changed")
            reasons += _changes(old.get("code", {}), comp["code"], "runs new code {}", "no longer runs {}",
                                "code of {} changed")
            ou, nu = old.get("upstream", {}), comp["upstream"]
            for k in sorted(set(ou) | set(nu)):
                if ou.get(k) != nu.get(k):
                    why = [r for r in (states[k].reasons if k in states else [])
                           if not r.startswith("upstream ") and r not in reasons]  # (not said twice)
                    reasons.append(f"upstream {k} changed" + (f" ({'; '.join(why)})" if why else ""))
            if not reasons:
                reasons.append("key changed")
        for u in stage.upstream:
            if states[u].state != "fresh" and not any(r.startswith(f"upstream {u} changed") for r in reasons):
                reasons.append(f"upstream {u} is {states[u].state}")
        return StageState(stage.name, "fresh" if not reasons else "stale", reasons, key, m)

    def status(self, verify: bool | set[str] = False) -> list[StageState]:
        """State of every stage, in order; `verify` (True, or a set of stage names) compares those stages'
        outputs with their recorded sha256."""
        states: dict[str, StageState] = {}
        for s in self.stages:
            key, comp = self.key(s, states)
            check = verify if isinstance(verify, bool) else s.name in verify
            states[s.name] = self.state(s, key, comp, states, check)
        return list(states.values())

    def _with_upstream(self, stage: str) -> set[str]:
        out, todo = set(), [stage]
        while todo:
            s = todo.pop()
            if s not in out:
                out.add(s)
                todo.extend(self.by_name[s].upstream)
        return out

    def verify(self, stage: str) -> None:
        """Raise a StageError when an output of `stage` or of a stage upstream of it differs from its manifest
        (only those stages' outputs are read)."""
        wanted = self._with_upstream(stage)
        for s in self.status(verify=wanted):
            bad = [r for r in s.reasons if r.startswith("output ")]
            if bad and s.name in wanted:
                raise StageError(f"stage {s.name}: {'; '.join(bad)} since it was written; rerun it with "
                                 f"`run --from {s.name}`")

    # ------------------------------------------------------------------ running
    def _cleanup_leftovers(self) -> None:
        """Finish or undo the swaps of killed runs, then remove their folders (under the project lock, so
        their owners are dead). A staging folder holding its manifest (written last) is a finished result
        whose rename into place was cut short: it is adopted, never discarded. A stage folder missing with
        only its retired predecessor left is restored (the runner's key check then decides if it is fresh)."""
        wd = self.project.work_dir
        if not wd.is_dir():
            return
        for s in self.stages:
            final = self.project.stage_dir(s.name)

            def newest(kind: str) -> list[Path]:
                return sorted((p for p in wd.glob(f".{s.name}.{kind}-*") if p.is_dir()),
                              key=lambda p: p.stat().st_mtime_ns, reverse=True)

            finished = [p for p in newest("partial") if (p / MANIFEST).is_file()]
            if finished:
                if final.exists():
                    os.replace(final, self.project.retired_dir(s.name, "adopt-" + uuid.uuid4().hex[:8]))
                os.replace(finished[0], final)
                log.info("%s: adopted the finished result of an interrupted run", s.name)
            elif not final.exists() and newest("old"):
                os.replace(newest("old")[0], final)
                log.info("%s: restored the previous result left by an interrupted run", s.name)
        for p in wd.iterdir():
            if p.is_dir() and p.name.startswith(".") and (".partial-" in p.name or ".old-" in p.name):
                shutil.rmtree(p, ignore_errors=True)

    def _ensure_work_dir(self) -> None:
        wd = self.project.work_dir
        if wd.exists() and not (wd / WORK_MARKER).exists() and all(_ours(p) for p in wd.iterdir()):
            (wd / WORK_MARKER).touch()  # left by an interrupted clean: only the pipeline's own files
        if wd.exists() and any(wd.iterdir()) and not (wd / WORK_MARKER).exists():
            raise InputError(f"work_dir {wd} exists and was not made by this pipeline; choose an empty or new "
                             f"folder in [project] work_dir", self.project.path)
        try:
            wd.mkdir(parents=True, exist_ok=True)
            (wd / WORK_MARKER).touch()
        except PermissionError:
            raise InputError("cannot create or write the work folder (permission denied); make it writable for this "
                             "user or set [project] work_dir to a folder you can write", wd) from None

    def select(self, from_stage: str | None, only: str | None) -> list[str]:
        """Names of the stages a run considers."""
        names = [s.name for s in self.stages]
        for n in (from_stage, only):
            if n is not None and n not in names:
                raise InputError(f"unknown stage {n!r}; stages: {', '.join(names)}")
        if only:
            return [only]
        if from_stage:
            return names[names.index(from_stage):]
        return names

    def run(self, from_stage: str | None = None, only: str | None = None, force: bool = False,
            until: str | None = None, include_last: bool = True) -> list[dict]:
        """Run the selected stages whose key changed or whose outputs are missing; return one record each.

        `until` stops at that stage (included unless include_last is False). Holds the project's lock."""
        with ProjectLock(self.project.work_dir, "run", self.wait_for_lock, self.quiet):
            return self._run(from_stage, only, force, until, include_last)

    def _run(self, from_stage, only, force, until, include_last) -> list[dict]:
        selected = self.select(from_stage, only)
        if until is not None:
            names = [s.name for s in self.stages]
            if until not in names:
                raise InputError(f"unknown stage {until!r}; stages: {', '.join(names)}")
            last = names.index(until) + (1 if include_last else 0)
            selected = [n for n in selected if names.index(n) < last]
        forced = set(selected) if (force or from_stage) else set()
        states: dict[str, StageState] = {}
        records = []
        # validate every stage, also those not selected, before anything is written: a project that will fail
        # for its inputs fails at once and writes nothing
        for s in self.stages:
            if s.validate is not None:
                s.validate(self.project, self.project.stage_conf(s.name, s.config))
            self._input_hashes(s)  # every input read once (then cached): an unreadable one fails here
        self._ensure_work_dir()
        self._cleanup_leftovers()
        try:
            for s in self.stages:
                key, comp = self.key(s, states)  # after the upstream stages ran: their new outputs' digests
                st = self.state(s, key, comp, states)
                if s.name not in selected:
                    states[s.name] = st
                    continue
                for u in s.upstream:
                    if states[u].state != "fresh":
                        raise PipelineError(f"stage {s.name!r} needs {u!r}, which is {states[u].state}; run "
                                            f"`run --until {s.name}` (the stages before it too), or run {u!r} "
                                            f"first")
                if st.state == "fresh" and s.name not in forced:
                    log.info("%-18s reused (key %s)", s.name, key[:12])
                    records.append({"stage": s.name, "ran": False, "seconds": 0.0})
                    states[s.name] = st
                    continue
                why = "forced" if s.name in forced and st.state == "fresh" else "; ".join(st.reasons)
                log.info("%-18s running (%s)", s.name, why)
                seconds = self._execute(s, key, comp)
                log.info("%-18s done in %.1f s", s.name, seconds)
                records.append({"stage": s.name, "ran": True, "seconds": seconds})
                states[s.name] = StageState(s.name, "fresh", [], key, self._read_manifest(s.name))
        finally:
            self.hasher.save()
        return records

    def _execute(self, stage: Stage, key: str, comp: dict) -> float:
        project = self.project
        token = f"{os.getpid()}-{uuid.uuid4().hex[:8]}"
        staging = project.staging_dir(stage.name, token)
        try:
            staging.mkdir(parents=True)
        except PermissionError:
            raise InputError("the work folder is not writable (permission denied); make it writable for this user or "
                             "set [project] work_dir to a folder you can write", project.work_dir) from None
        conf = project.stage_conf(stage.name, stage.config)
        upstream = {u: project.stage_dir(u) for u in stage.upstream}
        ex = project.executor
        ctx = StageContext(project, stage, conf, staging, upstream,
                           lambda: make_executor(ex.kind, ex.workers, ex.address), self.quiet)
        t0 = time.time()
        try:
            summary = stage.run(ctx) or {}
            write_json_atomic(staging / SUMMARY, summary)
            delay = float(os.environ.get("FILMTRI_DEBUG_SLOW_COMMIT_S", "0") or 0)
            if delay > 0:  # test hook: widens the window between outputs and manifest for the kill test
                time.sleep(delay)
            outputs = {}
            for p in sorted(staging.rglob("*")):
                if p.is_file():
                    rel = p.relative_to(staging).as_posix()
                    st = p.stat()  # (mtime and inode survive the rename of the folder into place)
                    outputs[rel] = {"size": st.st_size, "sha256": sha256_file(p), "mtime_ns": st.st_mtime_ns,
                                    "inode": st.st_ino}
            seconds = time.time() - t0
            manifest = {"stage": stage.name, "key": key, "components": comp, "outputs": outputs,
                        "started_unix": t0, "seconds": round(seconds, 3)}
            write_json_atomic(staging / MANIFEST, manifest)
        except Exception as e:
            shutil.rmtree(staging, ignore_errors=True)
            failure = stage_failure(stage.name, e)
            if failure is e:
                raise
            raise failure from e
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        finally:
            ctx.close()
        swap_folder(staging, project.stage_dir(stage.name), project.retired_dir(stage.name, token))
        return seconds

    # ------------------------------------------------------------------ cleaning
    def clean(self, stage: str | None = None) -> list[Path]:
        """Delete one stage's outputs, or the whole work folder; returns what was removed (holds the lock)."""
        with ProjectLock(self.project.work_dir, "clean", self.wait_for_lock, self.quiet):
            return self._clean(stage)

    def _clean(self, stage: str | None) -> list[Path]:
        wd = self.project.work_dir
        if not wd.exists():
            return []
        if not (wd / WORK_MARKER).exists():
            raise InputError(f"{wd} was not made by this pipeline; not deleting it", self.project.path)
        if stage is None:
            shutil.rmtree(wd)
            return [wd]
        if stage not in self.by_name:
            raise InputError(f"unknown stage {stage!r}; stages: {', '.join(self.by_name)}")
        d = self.project.stage_dir(stage)
        if d.exists():
            shutil.rmtree(d)
            return [d]
        return []
