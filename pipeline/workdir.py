"""The work folder: the one place that knows where each artifact, manifest and lock lives.

Layout:
    <workdir>/<artifact>/                 a once-scoped artifact (a stage's output folder)
    <workdir>/<artifact>/<item>/          one video's part of a per-video artifact
    <workdir>/<artifact>/.manifest.json   why that folder exists (see pipeline/manifest.py)
    <workdir>/.tmp-* and <artifact>/.tmp-*  outputs being written; never read as results
    <workdir>/.dlpose/lock                held by the one run allowed at a time
    <workdir>/.dlpose/hashes.json         content-hash cache keyed by (path, size, mtime)
    <workdir>/.dlpose/figures.json        run-level figures a command recorded (demo.wall_s)
    <workdir>/.dlpose/settings.json       the preset and config files the folder was made with
    <workdir>/metrics.json                the named figures of all stages and those, flat
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import secrets
import shutil
from pathlib import Path

from pipeline.errors import DlposeError

MANIFEST = ".manifest.json"
_CHUNK = 1 << 20


class Workdir:
    def __init__(self, root: Path):
        self.root = Path(root)
        self._lock_file = None
        self._hashes: dict[str, list] | None = None

    # -- where things live -------------------------------------------------------------
    def artifact(self, name: str, bound: dict[str, Path] | None = None) -> Path:
        """The folder of an artifact: its external binding if it has one, else in the workdir."""
        if bound and name in bound:
            return bound[name]
        return self.root / name

    def item(self, artifact: Path, item: str) -> Path:
        return artifact / item

    @property
    def engine_dir(self) -> Path:
        return self.root / ".dlpose"

    @property
    def metrics_file(self) -> Path:
        return self.root / "metrics.json"

    @property
    def run_figures_file(self) -> Path:
        return self.engine_dir / "figures.json"

    def run_figures(self) -> dict[str, float]:
        """Figures of a whole command rather than of a stage (no stage's manifest holds them)."""
        try:
            figures = json.loads(self.run_figures_file.read_text())
        except (OSError, ValueError):
            return {}
        return figures if isinstance(figures, dict) else {}

    def record_figures(self, figures: dict[str, float], drop: tuple[str, ...] = ()) -> None:
        """Add run-level figures (and take away those named in `drop`); metrics.json takes
        them in at its next collection."""
        self.engine_dir.mkdir(parents=True, exist_ok=True)
        kept = {name: value for name, value in self.run_figures().items() if name not in drop}
        merged = kept | {name: float(value) for name, value in figures.items()}
        write_json_atomic(self.run_figures_file, merged)

    @property
    def settings_file(self) -> Path:
        return self.engine_dir / "settings.json"

    def settings(self) -> dict | None:
        """The preset and config files (path and sha256) the folder was made with; None for a
        folder no run has recorded them in."""
        try:
            made = json.loads(self.settings_file.read_text())
        except (OSError, ValueError):
            return None
        return made if isinstance(made, dict) else None

    def record_settings(self, settings: dict) -> None:
        self.engine_dir.mkdir(parents=True, exist_ok=True)
        write_json_atomic(self.settings_file, settings)

    # -- guarding the folder -----------------------------------------------------------
    def open(self) -> None:
        """Create the work folder, check that it is writable, and take the run lock."""
        try:
            self.engine_dir.mkdir(parents=True, exist_ok=True)
            probe = self.engine_dir / f".probe-{os.getpid()}"
            probe.write_text("")
            probe.unlink()
            self._lock_file = open(self.engine_dir / "lock", "w")  # noqa: SIM115 (held until close)
        except OSError as exc:
            raise DlposeError(
                f"cannot use work folder {self.root}: {exc.strerror or exc}"
            ) from None
        try:
            fcntl.flock(self._lock_file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise DlposeError(f"another dlpose run is using the work folder {self.root}") from None

    def close(self) -> None:
        self.save_hashes()
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None

    def remove_leftovers(self) -> list[Path]:
        """Delete temporary folders of interrupted runs (only while holding the lock)."""
        removed = []
        for pattern in (".tmp-*", "*/.tmp-*", ".old-*", "*/.old-*"):
            for path in self.root.glob(pattern):
                if path.is_dir():
                    shutil.rmtree(path, ignore_errors=True)
                else:
                    path.unlink(missing_ok=True)
                removed.append(path)
        return removed

    # -- content hashes ----------------------------------------------------------------
    def _cache(self) -> dict[str, list]:
        if self._hashes is None:
            try:
                self._hashes = json.loads((self.engine_dir / "hashes.json").read_text())
            except (OSError, ValueError):
                self._hashes = {}
        return self._hashes

    def save_hashes(self) -> None:
        if self._hashes is None or not self.engine_dir.is_dir():
            return
        write_json_atomic(self.engine_dir / "hashes.json", self._hashes)

    def file_hash(self, path: Path) -> str:
        """sha256 of a file, cached by (absolute path, size, mtime_ns) as make and DVC do."""
        st = path.stat()
        key = str(path.resolve())
        cache = self._cache()
        hit = cache.get(key)
        if hit and hit[0] == st.st_size and hit[1] == st.st_mtime_ns:
            return hit[2]
        digest = sha256_of(path)
        cache[key] = [st.st_size, st.st_mtime_ns, digest]
        return digest

    def changed_file(self, folder: Path, recorded: dict[str, str]) -> str | None:
        """The first file of `folder` that differs from `recorded` (relative path -> sha256,
        as `file_digests` gave them when it was made), with how: "x.png changed", "x.png is
        missing", "x.png was added"; None when none does."""
        present = {f.relative_to(folder).as_posix(): f for f in iter_files(folder)}
        for name in sorted(recorded.keys() | present.keys()):
            if name not in present:
                return f"{name} is missing"
            if name not in recorded:
                return f"{name} was added"
            if self.file_hash(present[name]) != recorded[name]:
                return f"{name} changed"
        return None

    def content_hash(self, path: Path) -> str | None:
        """Hash of a file or of a folder's files (names starting with '.' are the engine's and
        are skipped); None if the path does not exist."""
        if path.is_file():
            return self.file_hash(path)
        if not path.is_dir():
            return None
        return self.files_hash(path, iter_files(path))

    def files_hash(self, folder: Path, files) -> str | None:
        """Hash of the named files of a folder, by their paths relative to it and contents;
        None if the folder does not exist."""
        if not folder.is_dir():
            return None
        digest = hashlib.sha256()
        for file in sorted(Path(f) for f in files):
            digest.update(file.relative_to(folder).as_posix().encode() + b"\0")
            digest.update(self.file_hash(file).encode())
        return digest.hexdigest()


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(_CHUNK):
            digest.update(block)
    return digest.hexdigest()


def file_digests(folder: Path) -> dict[str, str]:
    """relative path -> sha256 of every file below `folder` (the engine's '.' files left out):
    what an output folder held when it was made, to tell later whether it still does."""
    return {f.relative_to(folder).as_posix(): sha256_of(f) for f in sorted(iter_files(folder))}


#: folder -> (open lock file, how many holders in this process): holding() is re-entrant
_HELD: dict[Path, list] = {}
SOURCE_LOCK = ".dlpose-lock"


@contextlib.contextmanager
def holding(folder: Path, holder: str):
    """Hold a source folder that commands write into (a lab's annotations folder, which work
    folders may share): a second command holding it stops with one line naming who has it,
    instead of two exports racing for one round. Re-entrant within a process (`refine`
    holds it across its passes, each of which runs the pipeline)."""
    key = Path(folder).resolve()
    if key in _HELD:
        _HELD[key][1] += 1
    else:
        lock_path = key / SOURCE_LOCK
        try:
            key.mkdir(parents=True, exist_ok=True)
            handle = open(lock_path, "a+")  # noqa: SIM115 (held until the last holder ends)
        except OSError as exc:
            raise DlposeError(f"cannot use {folder}: {exc.strerror or exc}") from None
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            other = handle.read().strip() or "another dlpose command"
            handle.close()
            raise DlposeError(
                f"{folder} is in use by {other}: one command at a time writes into it; run "
                "again when that one has ended"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"{holder} (process {os.getpid()})\n")
        handle.flush()
        _HELD[key] = [handle, 1]
    try:
        yield
    finally:
        _HELD[key][1] -= 1
        if not _HELD[key][1]:
            handle = _HELD.pop(key)[0]
            with contextlib.suppress(OSError):
                handle.truncate(0)
            handle.close()


def iter_files(folder: Path):
    """Every regular file below `folder`, skipping names that start with '.'."""
    for dirpath, dirnames, filenames in os.walk(folder):
        dirnames[:] = [d for d in dirnames if not d.startswith(".")]
        for name in filenames:
            if not name.startswith("."):
                yield Path(dirpath) / name


def temp_for(final: Path) -> Path:
    """A fresh temporary sibling of `final`, promoted onto it by `promote`."""
    return final.parent / f".tmp-{final.name}-{secrets.token_hex(4)}"


def promote(tmp: Path, final: Path) -> None:
    """Put the finished folder `tmp` in place of `final` with renames only.

    A kill at any point leaves either the old complete folder, the new complete folder, or no
    folder at `final` (the old one parked under .old-*): never a partial one.
    """
    old = final.parent / f".old-{final.name}-{secrets.token_hex(4)}"
    if final.exists():
        os.rename(final, old)
    os.rename(tmp, final)
    if old.exists():
        shutil.rmtree(old, ignore_errors=True)


def write_json_atomic(path: Path, data) -> None:
    """`data` as `path`, whole or not at all: a failed write (a full disk) leaves the old file
    and no partial one beside it."""
    tmp = path.parent / f".tmp-{path.name}-{secrets.token_hex(4)}"
    try:
        tmp.write_text(json.dumps(data, indent=1, sort_keys=True))
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename is None:  # a failed write() names no file: say which one it was
            raise OSError(exc.errno, exc.strerror, str(path)) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
