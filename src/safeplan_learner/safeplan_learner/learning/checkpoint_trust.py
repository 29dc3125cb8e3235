"""Checkpoints are data, never code: the checks before a checkpoint file is read, and the announce format (no rclpy).

Every checkpoint is read by ``read_checkpoint`` and unpickled only by ``CheckpointFile.state``:
``torch.load(weights_only=True)`` on the very bytes that were checked and hashed (read once into
memory, so the file cannot be swapped between check and load). weights_only builds tensors,
dicts, lists, tuples, str, int, float, bool and None only; a file naming any other Python object
(``builtins.open``, or the numpy arrays of a fear checkpoint written before this module) is
refused and nothing of it runs. No safe globals are registered: the writers store plain values.

``read_checkpoint`` checks, in this order, before it reads a byte (each refusal a
``CheckpointRefused``, whose ``cause`` is one of ``REFUSAL_CAUSES``):

- ``outside_folder``: the path has a ``..`` part, or resolves (symlinks followed) outside the trusted folder;
- ``symlink``: the path is itself a symlink (the learner never writes one);
- ``unreadable``: it does not exist or cannot be stat'ed / opened;
- ``not_regular_file``: a FIFO, device, socket or directory (refused from ``lstat``, never opened, so nothing blocks);
- ``too_large``: more than ``max_bytes`` bytes (checked on stat and again while reading);
- ``digest_mismatch``: its SHA-256 is not the announced one.

``CheckpointFile.state`` then refuses ``unsafe_pickle`` (a pickle naming a Python object) and
``not_a_checkpoint`` (anything else torch cannot read as a dict of plain values). The announce
adds ``bad_announce`` (``decode_announce``) and ``no_checkpoint_dir`` (``CheckpointGate`` with no
trusted folder). Every message is one line naming the cause, with the path shortened by ``shown``.

Local loaders (``safeplan train --resume``, ``safeplan evaluate``, the policy node's ``checkpoint``
parameter) read a file the user named, with no digest to check: ``read_local_checkpoint``
trusts that file's own folder (symlinks followed: the user chose the link) and keeps the other rules.
"""
from __future__ import annotations

import dataclasses
import hashlib
import hmac
import io
import json
import os
import pickle
import re
import stat
import warnings
from pathlib import Path, PurePath
from typing import Callable

import torch

DEFAULT_MAX_ANNOUNCED_BYTES = 64 * 2**20  # a policy's weights are kilobytes; the learner's checkpoints stay far below
DEFAULT_MAX_LOCAL_BYTES = 2**30  # a fear run's resume checkpoint holds its replay buffers (~200 MB for egg)
MAX_ANNOUNCE_CHARS = 4096  # announce data longer than this is refused before it is parsed
SHOWN_CHARS = 120  # a path or text in a message is cut to this many characters (the middle elided)
ANNOUNCE_KEYS = frozenset({"path", "sha256", "epoch"})
REFUSAL_CAUSES = ("bad_announce", "no_checkpoint_dir", "outside_folder", "symlink", "unreadable", "not_regular_file",
                  "too_large", "digest_mismatch", "unsafe_pickle", "not_a_checkpoint")
_SHA256 = re.compile(r"[0-9a-f]{64}")
_CHUNK = 1 << 20


def shown(text, limit: int = SHOWN_CHARS) -> str:
    """``text`` as one printable line of at most ``limit`` characters: non-printables become '?',
    a longer text keeps its start and end around '...'."""
    text = str(text)
    if len(text) > limit:
        head = (limit - 3) // 2
        text = f"{text[:head]}...{text[len(text) - (limit - 3 - head):]}"
    return "".join(c if c.isprintable() else "?" for c in text)


class CheckpointRefused(ValueError):
    """A checkpoint (or announce) refused before any of it was used; ``cause`` is one of REFUSAL_CAUSES,
    the message one line: ``checkpoint refused (<cause>): <subject, shortened>: <detail>``."""

    def __init__(self, cause: str, subject, detail: str):
        assert cause in REFUSAL_CAUSES, cause
        self.cause, self.subject = cause, shown(subject)
        super().__init__(f"checkpoint refused ({cause}): {self.subject}: {shown(detail, 4 * SHOWN_CHARS)}")


@dataclasses.dataclass(frozen=True)
class CheckpointRef:
    """Which checkpoint: ``path`` (absolute), ``sha256`` (64 lowercase hex digits of the file's bytes), ``epoch`` (>= 0)."""

    path: str
    sha256: str
    epoch: int


def encode_announce(ref: CheckpointRef) -> str:
    """The checkpoint_announce data for ``ref``: ``{"path": ..., "sha256": ..., "epoch": N}``;
    CheckpointRefused if a receiver would refuse it (e.g. a path too long for MAX_ANNOUNCE_CHARS)."""
    data = json.dumps({"path": str(ref.path), "sha256": ref.sha256, "epoch": ref.epoch})
    decode_announce(data)
    return data


def _unique_keys(pairs: list) -> dict:
    keys = [key for key, _ in pairs]
    if len(set(keys)) != len(keys):
        raise ValueError("a key appears twice")
    return dict(pairs)


def decode_announce(data) -> CheckpointRef:
    """The CheckpointRef of announce ``data`` (a str of at most MAX_ANNOUNCE_CHARS: one JSON object with
    exactly path (absolute, str), sha256 (64 lowercase hex digits) and epoch (int >= 0)); else
    CheckpointRefused('bad_announce')."""
    if not isinstance(data, str):
        raise CheckpointRefused("bad_announce", type(data).__name__, "announce data must be a str")
    if len(data) > MAX_ANNOUNCE_CHARS:
        raise CheckpointRefused("bad_announce", data, f"{len(data)} characters, more than {MAX_ANNOUNCE_CHARS}")
    try:
        value = json.loads(data, object_pairs_hook=_unique_keys)
    except (ValueError, RecursionError) as error:
        raise CheckpointRefused("bad_announce", data, f"not JSON ({type(error).__name__}: {error})") from None
    if not isinstance(value, dict) or set(value) != ANNOUNCE_KEYS:
        keys = sorted(value) if isinstance(value, dict) else type(value).__name__
        raise CheckpointRefused("bad_announce", data, f"want an object with keys epoch, path, sha256; got {keys}")
    path, sha256, epoch = value["path"], value["sha256"], value["epoch"]
    if not isinstance(path, str) or not os.path.isabs(path) or "\x00" in path:
        raise CheckpointRefused("bad_announce", data, "path must be an absolute path string")
    if not isinstance(sha256, str) or not _SHA256.fullmatch(sha256):
        raise CheckpointRefused("bad_announce", data, "sha256 must be 64 lowercase hex digits")
    if type(epoch) is not int or not 0 <= epoch < 2**63:
        raise CheckpointRefused("bad_announce", data, "epoch must be an integer in [0, 2^63)")
    return CheckpointRef(path, sha256, epoch)


@dataclasses.dataclass(frozen=True)
class CheckpointFile:
    """The checked bytes of one checkpoint: ``path`` (resolved), ``data``, ``sha256`` (hex of data)."""

    path: Path
    data: bytes
    sha256: str

    def state(self) -> dict:
        """The checkpoint's dict, unpickled with ``torch.load(weights_only=True)`` onto the CPU from ``data``;
        CheckpointRefused('unsafe_pickle') for a pickle naming a Python object, ('not_a_checkpoint') otherwise."""
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # torch's notes on odd pickle protocols are the file's, not ours
                state = torch.load(io.BytesIO(self.data), map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as error:
            named = re.search(r"Unsupported global: GLOBAL (\S+)", str(error))
            if named:
                raise CheckpointRefused("unsafe_pickle", self.path, f"it names the Python object {shown(named[1], 80)}; "
                                        "only tensors and plain values are loaded (nothing of it ran; a checkpoint "
                                        "holding numpy arrays, from before issue 20, must be rewritten)") from None
            operand = re.search(r"Unsupported operand \d+", str(error))
            raise CheckpointRefused("not_a_checkpoint", self.path, "not a torch checkpoint of plain values"
                                    + (f" ({operand[0]})" if operand else "")) from None
        except Exception as error:  # noqa: BLE001 - torch raises RuntimeError, EOFError, ... on garbage
            first = str(error).splitlines()[0] if str(error) else ""
            raise CheckpointRefused("not_a_checkpoint", self.path, f"{type(error).__name__}: {first}") from None
        if not isinstance(state, dict):
            raise CheckpointRefused("not_a_checkpoint", self.path, f"holds a {type(state).__name__}, not a dict")
        return state


def read_checkpoint(path, folder, sha256: str | None = None, max_bytes: int = DEFAULT_MAX_ANNOUNCED_BYTES) -> CheckpointFile:
    """The bytes of checkpoint ``path`` after the module's checks (inside ``folder``, no symlink, a regular
    file of at most ``max_bytes`` bytes, SHA-256 ``sha256`` when given); CheckpointRefused otherwise."""
    raw = Path(path)
    if ".." in PurePath(raw).parts:
        raise CheckpointRefused("outside_folder", path, "the path has a '..' part")
    try:
        root, target = Path(folder).resolve(strict=True), raw.resolve()
    except (OSError, RuntimeError, ValueError) as error:
        raise CheckpointRefused("unreadable", path, f"cannot resolve it or the folder {shown(folder)} "
                                f"({type(error).__name__})") from None
    if not target.is_relative_to(root):
        raise CheckpointRefused("outside_folder", path, f"resolves outside the checkpoint folder {shown(root)}")
    try:
        info = os.lstat(raw)
    except (OSError, ValueError) as error:
        raise CheckpointRefused("unreadable", path, f"cannot stat it ({type(error).__name__})") from None
    if stat.S_ISLNK(info.st_mode):
        raise CheckpointRefused("symlink", path, "the path is a symlink; name the file itself")
    if not stat.S_ISREG(info.st_mode):
        raise CheckpointRefused("not_regular_file", path, f"a {_kind(info.st_mode)}, not a regular file (not opened)")
    if info.st_size > max_bytes:
        raise CheckpointRefused("too_large", path, f"{info.st_size} bytes, more than {max_bytes}")
    try:
        descriptor = os.open(target, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as error:
        raise CheckpointRefused("unreadable", path, f"cannot open it ({type(error).__name__})") from None
    with os.fdopen(descriptor, "rb") as stream:
        opened = os.fstat(stream.fileno())
        if not stat.S_ISREG(opened.st_mode) or (opened.st_dev, opened.st_ino) != (info.st_dev, info.st_ino):
            raise CheckpointRefused("not_regular_file", path, "it changed while it was checked")
        data, digest = bytearray(), hashlib.sha256()
        while len(data) <= max_bytes and (chunk := stream.read(_CHUNK)):
            data += chunk
            digest.update(chunk)
    if len(data) > max_bytes:
        raise CheckpointRefused("too_large", path, f"grew past {max_bytes} bytes while it was read")
    found = digest.hexdigest()
    if sha256 is not None and not hmac.compare_digest(found, sha256):
        raise CheckpointRefused("digest_mismatch", path, f"SHA-256 {found[:16]}... is not the announced {sha256[:16]}...")
    return CheckpointFile(target, bytes(data), found)


def read_local_checkpoint(path, max_bytes: int = DEFAULT_MAX_LOCAL_BYTES) -> CheckpointFile:
    """``read_checkpoint`` for a file the user named: the trusted folder is the file's own (symlinks
    resolved first), no digest; still a regular file of at most ``max_bytes`` bytes, loaded weights_only."""
    try:
        resolved = Path(path).resolve()
    except (OSError, RuntimeError, ValueError) as error:
        raise CheckpointRefused("unreadable", path, f"cannot resolve it ({type(error).__name__})") from None
    return read_checkpoint(resolved, resolved.parent, None, max_bytes)


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "directory"), (stat.S_ISFIFO, "FIFO"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket")):
        if test(mode):
            return name
    return "special file"


class CheckpointGate:
    """What the policy node does with each checkpoint_announce: decode it, skip the checkpoint already
    acting (same digest), read the file under ``read_checkpoint``'s rules from ``folder`` (None: every
    announce is refused, 'no_checkpoint_dir'), check its epoch is the announced one, and hand the state to
    ``apply``. A refusal changes nothing but ``refused[cause]`` and ``last_refusal``, and is raised."""

    def __init__(self, folder=None, max_bytes: int = DEFAULT_MAX_ANNOUNCED_BYTES):
        self.folder = Path(folder) if folder else None
        self.max_bytes = int(max_bytes)
        self.refused = dict.fromkeys(REFUSAL_CAUSES, 0)
        self.reloads = 0
        self.current: str | None = None  # SHA-256 of the checkpoint acting (None: fresh weights)
        self.last_refusal = ""

    def receive(self, data, apply: Callable[[dict, CheckpointFile], None]) -> CheckpointRef | None:
        """Load announce ``data`` through ``apply(state, file)`` (which raises ValueError for a state it cannot
        use); returns its CheckpointRef, or None when that checkpoint is already acting. CheckpointRefused
        when refused (counted)."""
        try:
            ref = decode_announce(data)
            if ref.sha256 == self.current:
                return None  # the latched announce of the weights already acting
            if self.folder is None:
                raise CheckpointRefused("no_checkpoint_dir", ref.path, "no checkpoint folder is configured (set "
                                        "checkpoint_dir, or checkpoint), so no announced file is trusted")
            file = read_checkpoint(ref.path, self.folder, ref.sha256, self.max_bytes)
            state = file.state()
            epoch = state.get("epoch")
            if type(epoch) is not int or epoch != ref.epoch:
                raise CheckpointRefused("bad_announce", ref.path, f"announces epoch {ref.epoch}, the file holds "
                                        f"{shown(repr(epoch), 40)}")
            try:
                apply(state, file)
            except CheckpointRefused:
                raise
            except ValueError as error:
                raise CheckpointRefused("not_a_checkpoint", file.path, str(error)) from None
        except CheckpointRefused as refusal:
            self.refused[refusal.cause] += 1
            self.last_refusal = str(refusal)
            raise
        self.current = file.sha256
        self.reloads += 1
        return ref

    def report(self) -> dict:
        """Counts for /diagnostics: ``checkpoint_reloads`` and ``checkpoint_refused_<cause>`` for every cause."""
        return {"checkpoint_reloads": self.reloads, **{f"checkpoint_refused_{c}": n for c, n in self.refused.items()}}
