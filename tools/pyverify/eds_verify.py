#!/usr/bin/env python3
"""Independent verifier for EdgeSentry evidence bundles (format version 1).

Written from docs/formats.md alone, never from the Rust source, as a second implementation
next to `eds-verify`; the golden vectors in tests/vectors check it. Section numbers in
comments (§n) refer to that document. Where the document leaves a choice open, the choice
made is marked "Spec gap:" in a comment.

    python3 eds_verify.py BUNDLE [--pubkey HEX]... [--trusted-keys FILE] [--json]

Exit status: 0 valid, 1 invalid, 2 could not run.
"""

from __future__ import annotations

import argparse
import base64
import binascii
import hashlib
import json
import os
import re
import stat
import sys
import errno
import unicodedata
from dataclasses import dataclass, field
from typing import Iterator

EXIT_VALID = 0
EXIT_INVALID = 1
EXIT_CANNOT_RUN = 2

try:
    import blake3
except ImportError as missing:  # pragma: no cover - depends on the environment
    _message = (f"missing Python module {missing.name or missing}; "
                "run: python3 -m pip install blake3")
    if "--json" in sys.argv[1:]:
        print(json.dumps({"valid": None, "error": _message}))
    else:
        print(f"eds_verify: cannot verify: {_message}", file=sys.stderr)
    sys.exit(EXIT_CANNOT_RUN)


# ---------------------------------------------------------------------------------------------
# Reason codes (§5)
# ---------------------------------------------------------------------------------------------

TRUNCATED = "truncated"
TRAILING_BYTES = "trailing_bytes"
MALFORMED = "malformed"
DEVICE_MISMATCH = "device_mismatch"
WRONG_GENESIS = "wrong_genesis"
SEQUENCE_GAP = "sequence_gap"
SEQUENCE_REGRESSION = "sequence_regression"
EQUIVOCATION = "equivocation"
UNKNOWN_KEY = "unknown_key"
REVOKED_KEY = "revoked_key"
BAD_SIGNATURE = "bad_signature"
PREV_HASH_MISMATCH = "prev_hash_mismatch"
TIMESTAMP_REGRESSION = "timestamp_regression"
BLOB_MISSING = "blob_missing"
BLOB_LENGTH_MISMATCH = "blob_length_mismatch"
BLOB_HASH_MISMATCH = "blob_hash_mismatch"
EMPTY_CHAIN = "empty_chain"
CHECKPOINT_MISSING = "checkpoint_missing"
CHECKPOINT_INVALID = "checkpoint_invalid"
RECORDS_WITHHELD = "records_withheld"
CHECKPOINT_MISMATCH = "checkpoint_mismatch"
NON_REGULAR_FILE = "non_regular_file"
UNKNOWN_FILE = "unknown_file"
MANIFEST_MISMATCH = "manifest_mismatch"
KEY_FILE_MISMATCH = "key_file_mismatch"
README_MISMATCH = "readme_mismatch"

MESSAGES = {
    TRUNCATED: "input ends early",
    TRAILING_BYTES: "bytes after the record's signature",
    MALFORMED: "not a valid encoding",
    DEVICE_MISMATCH: "device_id differs from the first record's",
    WRONG_GENESIS: "not a valid genesis record",
    SEQUENCE_GAP: "sequence skips ahead",
    SEQUENCE_REGRESSION: "a record seen before, repeated",
    EQUIVOCATION: "a second, different record with an earlier sequence",
    UNKNOWN_KEY: "signed by a key that is not trusted or not the chain's current key",
    REVOKED_KEY: "signed by a revoked or retired key",
    BAD_SIGNATURE: "signature does not verify",
    PREV_HASH_MISMATCH: "prev_hash is not the previous record's hash",
    TIMESTAMP_REGRESSION: "timestamp before the previous record's",
    BLOB_MISSING: "blob content missing from blobs/",
    BLOB_LENGTH_MISMATCH: "blob length differs from its descriptor",
    BLOB_HASH_MISMATCH: "blob BLAKE3 differs from its descriptor",
    EMPTY_CHAIN: "records.bin holds no record",
    CHECKPOINT_MISSING: "no readable checkpoint.txt",
    CHECKPOINT_INVALID: "checkpoint is not a valid signed checkpoint of this device",
    RECORDS_WITHHELD: "the checkpoint commits to more records than the bundle holds",
    CHECKPOINT_MISMATCH: "checkpoint root differs from the records' Merkle root",
    NON_REGULAR_FILE: "a bundle entry is not a regular file (or folder) where one is expected",
    UNKNOWN_FILE: "the bundle holds an entry §6 does not explain",
    MANIFEST_MISMATCH: "manifest.json contradicts the verified chain or is malformed",
    KEY_FILE_MISMATCH: "keys/ contradicts the verified chain or manifest.json",
    README_MISMATCH: "README.txt is not the fixed text",
}


class CannotRun(Exception):
    """A problem that prevents verification (exit 2); never a verdict about the bundle."""


class DecodeError(Exception):
    """Internal: the stream, a frame or a record failed to decode (§3, §2). Always caught and
    turned into a Failure with sequence null; `in_header` failures also have index null."""

    def __init__(self, code: str, detail: str, in_header: bool = False):
        super().__init__(detail)
        self.code = code
        self.detail = detail
        self.in_header = in_header


@dataclass(frozen=True)
class Failure:
    code: str
    index: int | None
    sequence: int | None
    detail: str = ""

    @property
    def message(self) -> str:
        return self.detail or MESSAGES[self.code]


# ---------------------------------------------------------------------------------------------
# Hashes and key ids (§4, §7, §8)
# ---------------------------------------------------------------------------------------------

HASH_LEN = 32
ZERO_HASH = bytes(HASH_LEN)
KEY_ID_DOMAIN = b"edgesentry/key-id/v1\x00"
RECORD_SIGNING_DOMAIN = b"edgesentry/record/v1\x00"


def blake3_hash(data: bytes) -> bytes:
    return blake3.blake3(data).digest()  # 32-byte output, unkeyed


def sha256(data: bytes) -> bytes:
    return hashlib.sha256(data).digest()


def record_key_id(public_key: bytes) -> bytes:
    """§4.3: the 16-byte key id carried in records."""
    return blake3_hash(KEY_ID_DOMAIN + public_key)[:16]


def note_key_id(name: str, public_key: bytes) -> bytes:
    """§8.1: the 4-byte signed-note key ID of an Ed25519 key (signature type 0x01)."""
    return sha256(name.encode("utf-8") + b"\n" + b"\x01" + public_key)[:4]


# ---------------------------------------------------------------------------------------------
# Ed25519 (§2 "Signature validity")
# ---------------------------------------------------------------------------------------------
# The rule of §2 (cofactored): S < L; R is a canonical encoding of a point that is not of small
# order; the public key A was vetted (canonical, not of small order, no torsion component); and
# [8]([S]B - R - [k]A) is the identity, k = SHA-512(R || A || message) mod L. Implemented here in
# plain integers (extended twisted-Edwards coordinates, RFC 8032 §5.1.4), because common
# libraries (OpenSSL's, libsodium's) check the cofactorless equation instead.

_P = 2**255 - 19
_L = 2**252 + 27742317777372353535851937790883648493
_D = (-121665 * pow(121666, -1, _P)) % _P
_SQRT_M1 = pow(2, (_P - 1) // 4, _P)

Point = tuple[int, int, int, int]  # extended coordinates (X, Y, Z, T), x = X/Z, y = Y/Z
_IDENTITY: Point = (0, 1, 1, 0)


def decode_point(encoding: bytes) -> Point | None:
    """RFC 8032 §5.1.3 point decoding, or None. This returns a point exactly when re-encoding
    it gives the same 32 bytes: it rejects y >= p and x = 0 with the sign bit set (§2)."""
    if len(encoding) != 32:
        return None
    n = int.from_bytes(encoding, "little")
    sign = n >> 255
    y = n & ((1 << 255) - 1)
    if y >= _P:
        return None
    u = (y * y - 1) % _P
    v = (_D * y * y + 1) % _P
    x2 = u * pow(v, -1, _P) % _P
    x = pow(x2, (_P + 3) // 8, _P)
    if (x * x - x2) % _P != 0:
        x = x * _SQRT_M1 % _P
        if (x * x - x2) % _P != 0:
            return None
    if x == 0 and sign == 1:
        return None
    if x & 1 != sign:
        x = _P - x
    return (x, y, 1, x * y % _P)


def _point_add(p: Point, q: Point) -> Point:
    """RFC 8032 §5.1.4 addition in extended coordinates (a = -1); complete for Ed25519."""
    x1, y1, z1, t1 = p
    x2, y2, z2, t2 = q
    a = (y1 - x1) * (y2 - x2) % _P
    b = (y1 + x1) * (y2 + x2) % _P
    c = 2 * t1 * t2 * _D % _P
    d = 2 * z1 * z2 % _P
    e, f, g, h = b - a, d - c, d + c, b + a
    return (e * f % _P, g * h % _P, f * g % _P, e * h % _P)


def _point_neg(p: Point) -> Point:
    x, y, z, t = p
    return (-x % _P, y, z, -t % _P)


def _scalar_mul(n: int, p: Point) -> Point:
    q = _IDENTITY
    while n > 0:
        if n & 1:
            q = _point_add(q, p)
        p = _point_add(p, p)
        n >>= 1
    return q


def _is_identity(p: Point) -> bool:
    x, y, z, _ = p
    return x % _P == 0 and (y - z) % _P == 0


_B_Y = 4 * pow(5, -1, _P) % _P
_BASE = decode_point(_B_Y.to_bytes(32, "little"))


def has_small_order(p: Point) -> bool:
    """True if [8]P is the identity (P lies in the torsion subgroup)."""
    return _is_identity(_scalar_mul(8, p))


def is_usable_public_key(public_key: bytes) -> bool:
    """§2: how a public key is vetted before it becomes trusted."""
    point = decode_point(public_key)
    return (point is not None and not has_small_order(point)
            and _is_identity(_scalar_mul(_L, point)))


def ed25519_verify(public_key: bytes, message: bytes, signature: bytes) -> bool:
    """§2 "Signature validity", for a vetted public key."""
    if len(public_key) != 32 or len(signature) != 64:
        return False
    s = int.from_bytes(signature[32:], "little")
    if s >= _L:
        return False
    r_point = decode_point(signature[:32])
    if r_point is None or has_small_order(r_point):
        return False
    a_point = decode_point(public_key)
    if a_point is None:
        return False
    k = int.from_bytes(hashlib.sha512(signature[:32] + public_key + message).digest(),
                       "little") % _L
    lhs = _point_add(_scalar_mul(s, _BASE), _point_neg(_point_add(r_point,
                                                                 _scalar_mul(k, a_point))))
    return _is_identity(_scalar_mul(8, lhs))


# ---------------------------------------------------------------------------------------------
# Record (§2)
# ---------------------------------------------------------------------------------------------

RECORD_MAGIC = b"EDSR"
FORMAT_VERSION = 1
MAX_RECORD_LEN = 131072
MAX_PAYLOAD_LEN = 65536
MAX_BLOBS = 32
SIGNATURE_LEN = 64
PUBLIC_KEY_LEN = 32

KINDS = {1: "report", 2: "sweep", 3: "flag", 4: "mission_start", 5: "mission_end",
         6: "key_rotation", 7: "note"}
KIND_KEY_ROTATION = 6

_DEVICE_ID_RE = re.compile(rb"[A-Za-z0-9][A-Za-z0-9._:-]{0,63}")
_BLOB_NAME_RE = re.compile(rb"[A-Za-z0-9_-][A-Za-z0-9._-]{0,127}")


@dataclass(frozen=True)
class ReferenceModel:
    name: str
    blake3: bytes


@dataclass(frozen=True)
class BlobDescriptor:
    name: str
    media_type: str
    length: int
    blake3: bytes


@dataclass(frozen=True)
class Record:
    raw: bytes                      # body || signature, exactly as framed
    kind: int
    device_id: str
    key_id: bytes
    sequence: int
    timestamp_ms: int
    prev_hash: bytes
    sensor_serial: str
    reference_model: ReferenceModel | None
    software_version: str
    blobs: tuple[BlobDescriptor, ...]
    payload: bytes
    signature: bytes

    @property
    def body(self) -> bytes:
        return self.raw[:-SIGNATURE_LEN]

    @property
    def signed_message(self) -> bytes:
        return RECORD_SIGNING_DOMAIN + self.body

    @property
    def hash(self) -> bytes:
        return blake3_hash(self.raw)


@dataclass
class Reader:
    """A cursor over one record's bytes, reading fields in table order (§2 "Decoding order").
    A read past the end is `truncated`: the record needs more bytes than its frame holds."""

    data: bytes
    pos: int = 0

    @property
    def remaining(self) -> int:
        return len(self.data) - self.pos

    def take(self, n: int, what: str) -> bytes:
        if n > self.remaining:
            raise DecodeError(TRUNCATED, f"{what}: needs {n} bytes, {self.remaining} left")
        chunk = self.data[self.pos:self.pos + n]
        self.pos += n
        return chunk

    def uint(self, size: int, what: str) -> int:
        return int.from_bytes(self.take(size, what), "big")

    def u8(self, what: str) -> int:
        return self.uint(1, what)

    def u32(self, what: str) -> int:
        return self.uint(4, what)

    def u64(self, what: str) -> int:
        return self.uint(8, what)

    def str8(self, what: str, min_len: int, max_len: int) -> bytes:
        """The length byte and the n bytes are read first, then the length range is checked;
        the caller checks the characters."""
        n = self.u8(f"{what} length")
        value = self.take(n, what)
        if not min_len <= n <= max_len:
            raise _malformed(f"{what}: length {n} outside {min_len}..{max_len}")
        return value


def _malformed(what: str) -> DecodeError:
    return DecodeError(MALFORMED, what)


def _ascii_in_range(value: bytes, lo: int, hi: int, what: str) -> str:
    if any(b < lo or b > hi for b in value):
        raise _malformed(f"{what}: byte outside 0x{lo:02x}..0x{hi:02x}")
    return value.decode("ascii")


def _utf8_without_controls(value: bytes, what: str) -> str:
    try:
        text = value.decode("utf-8")
    except UnicodeDecodeError:
        raise _malformed(f"{what}: not UTF-8") from None
    if any(unicodedata.category(c) == "Cc" for c in text):
        raise _malformed(f"{what}: control character")
    return text


def _decode_device_id(r: Reader) -> str:
    value = r.str8("device_id", 1, 64)
    if not _DEVICE_ID_RE.fullmatch(value):
        raise _malformed("device_id: bad character or first byte")
    return value.decode("ascii")


def _decode_reference_model(r: Reader) -> ReferenceModel | None:
    present = r.u8("reference_model.present")
    if present == 0:
        return None
    if present != 1:
        raise _malformed(f"reference_model.present = {present}")
    name = _utf8_without_controls(r.str8("reference_model.name", 1, 255), "reference_model.name")
    return ReferenceModel(name=name, blake3=r.take(HASH_LEN, "reference_model.blake3"))


def _decode_blob(r: Reader) -> BlobDescriptor:
    name = r.str8("blob.name", 1, 128)
    if not _BLOB_NAME_RE.fullmatch(name):
        raise _malformed("blob.name: bad character or leading '.'")
    media_type = _ascii_in_range(r.str8("blob.media_type", 1, 127), 0x21, 0x7E, "blob.media_type")
    length = r.u64("blob.length")
    digest = r.take(HASH_LEN, "blob.blake3")
    return BlobDescriptor(name=name.decode("ascii"), media_type=media_type, length=length,
                          blake3=digest)


def _decode_blobs(r: Reader) -> tuple[BlobDescriptor, ...]:
    count = r.u8("blob_count")
    if count > MAX_BLOBS:
        raise _malformed(f"blob_count {count} > {MAX_BLOBS}")
    blobs = tuple(_decode_blob(r) for _ in range(count))
    # Spec gap: the order rule belongs to field 15 as a whole, so it is checked once every
    # descriptor is read: descriptors out of order and a record that ends inside a later
    # descriptor is `truncated`, not `malformed`.
    names = [b.name.encode("ascii") for b in blobs]
    if any(a >= b for a, b in zip(names, names[1:])):
        raise _malformed("blob names not strictly ascending")
    return blobs


def _decode_payload(r: Reader, kind: int) -> bytes:
    length = r.u32("payload_length")
    if length > MAX_PAYLOAD_LEN:
        raise _malformed(f"payload_length {length} > {MAX_PAYLOAD_LEN}")
    payload = r.take(length, "payload")
    # Spec gap: the kind-specific rule belongs to field 17, so it is checked once the payload
    # is read, not with the range of payload_length.
    if kind == KIND_KEY_ROTATION and len(payload) != PUBLIC_KEY_LEN:
        raise _malformed(f"key_rotation payload is {len(payload)} bytes, not 32")
    return payload


def decode_record(data: bytes) -> Record:
    """Decode one record (§2.1); raises DecodeError (truncated, malformed, trailing_bytes)."""
    if len(data) > MAX_RECORD_LEN:
        raise _malformed(f"record longer than {MAX_RECORD_LEN} bytes")
    r = Reader(data)
    if r.take(4, "magic") != RECORD_MAGIC:
        raise _malformed("bad record magic")
    version = r.u8("format_version")
    if version != FORMAT_VERSION:
        raise _malformed(f"format_version {version}")
    kind = r.u8("kind")
    if kind not in KINDS:
        raise _malformed(f"unknown kind {kind}")
    device_id = _decode_device_id(r)
    key_id = r.take(16, "key_id")
    sequence = r.u64("sequence")
    timestamp_ms = r.u64("timestamp_ms")
    prev_hash = r.take(HASH_LEN, "prev_hash")
    sensor_serial = _ascii_in_range(r.str8("sensor_serial", 0, 128), 0x20, 0x7E, "sensor_serial")
    reference_model = _decode_reference_model(r)
    software_version = _ascii_in_range(r.str8("software_version", 1, 64), 0x21, 0x7E,
                                       "software_version")
    blobs = _decode_blobs(r)
    payload = _decode_payload(r, kind)
    signature = r.take(SIGNATURE_LEN, "signature")
    if r.remaining:
        raise DecodeError(TRAILING_BYTES, f"{r.remaining} bytes after the signature")
    return Record(raw=data, kind=kind, device_id=device_id, key_id=key_id, sequence=sequence,
                  timestamp_ms=timestamp_ms, prev_hash=prev_hash, sensor_serial=sensor_serial,
                  reference_model=reference_model, software_version=software_version,
                  blobs=blobs, payload=payload, signature=signature)


# ---------------------------------------------------------------------------------------------
# Record stream (§3)
# ---------------------------------------------------------------------------------------------

STREAM_MAGIC = b"EDSRECS1"
FRAME_PREFIX_LEN = 4


def iter_frames(stream: bytes) -> Iterator[bytes]:
    """Yield the record bytes of each frame, lazily: a framing error is raised only after
    every complete frame before it was yielded (and verified), as §3 requires."""
    if len(stream) < len(STREAM_MAGIC):
        raise DecodeError(TRUNCATED, "file shorter than the EDSRECS1 magic", in_header=True)
    if stream[:len(STREAM_MAGIC)] != STREAM_MAGIC:
        raise DecodeError(MALFORMED, "records.bin does not start with EDSRECS1", in_header=True)
    pos = len(STREAM_MAGIC)
    while pos < len(stream):
        if len(stream) - pos < FRAME_PREFIX_LEN:
            raise DecodeError(TRUNCATED, "file ends inside a frame length")
        length = int.from_bytes(stream[pos:pos + FRAME_PREFIX_LEN], "big")
        pos += FRAME_PREFIX_LEN
        if not 1 <= length <= MAX_RECORD_LEN:
            raise _malformed(f"frame length {length} outside 1..{MAX_RECORD_LEN}")
        if len(stream) - pos < length:
            raise DecodeError(TRUNCATED, f"frame of {length} bytes, {len(stream) - pos} left")
        yield stream[pos:pos + length]
        pos += length


# ---------------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------------

def _io_error(path: str, error: OSError) -> CannotRun:
    return CannotRun(f"cannot read {path}: {error.strerror or error}")


def is_regular_file(path: str) -> bool | None:
    """True for a regular file, False for anything else that exists, None if nothing is there.
    Follows symbolic links: for the caller's own files (keys, later checkpoints), not for
    bundle entries (see `bundle_entry_kind`). Checked before opening, so that e.g. a FIFO is
    never opened."""
    try:
        mode = os.stat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as e:
        raise _io_error(path, e) from None
    return stat.S_ISREG(mode)


def describe_mode(mode: int) -> str:
    if stat.S_ISLNK(mode):
        return "a symbolic link"
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISSOCK(mode):
        return "a socket"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISCHR(mode):
        return "a character device"
    return "not a regular file"


class NotRegular(Exception):
    """Internal: a bundle entry is not a regular file (§6): `non_regular_file`."""


def open_bundle_file(path: str) -> tuple[int, int] | None:
    """(file descriptor, length) of a regular file inside the bundle, None if nothing is there;
    NotRegular for anything else. Never follows a symbolic link and never opens a FIFO or
    device: the type is checked with lstat first, the open uses O_NOFOLLOW | O_NONBLOCK, and
    the opened file's type is checked again (§6)."""
    try:
        mode = os.lstat(path).st_mode
    except (FileNotFoundError, NotADirectoryError):
        return None
    except OSError as e:
        raise _io_error(path, e) from None
    if not stat.S_ISREG(mode):
        raise NotRegular(f"{path} is {describe_mode(mode)}, not a regular file")
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        return None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise NotRegular(f"{path} is a symbolic link, not a regular file") from None
        raise _io_error(path, e) from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise NotRegular(f"{path} is {describe_mode(st.st_mode)}, not a regular file")
    return fd, st.st_size


def read_bundle_file(path: str, limit: int) -> bytes | None:
    """At most `limit` bytes of a regular bundle file (None if missing; NotRegular)."""
    opened = open_bundle_file(path)
    if opened is None:
        return None
    fd, _ = opened
    try:
        with os.fdopen(fd, "rb") as f:
            return f.read(limit)
    except OSError as e:
        raise _io_error(path, e) from None


def read_file(path: str, limit: int = -1) -> bytes:
    """The bytes of a regular file; CannotRun if there is none or it cannot be read."""
    if not is_regular_file(path):
        raise CannotRun(f"{path} is missing or not a regular file")
    try:
        with open(path, "rb") as f:
            return f.read(limit)
    except OSError as e:
        raise _io_error(path, e) from None


# ---------------------------------------------------------------------------------------------
# Trusted keys (§5, §9.2)
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TrustedKey:
    public_key: bytes
    revoked: bool

    @property
    def key_id(self) -> bytes:
        return record_key_id(self.public_key)


_HEX_KEY_RE = re.compile(r"[0-9a-fA-F]{64}")
_BLANKS = " \t"
_FIELD_SEPARATOR_RE = re.compile(r"[ \t]+")
KEY_STATUSES = {"active": False, "revoked": True}   # status word -> revoked


def parse_public_key_hex(text: str, where: str) -> bytes:
    """64 hex digits of either case, vetted as §2 requires of every key that becomes trusted."""
    if not _HEX_KEY_RE.fullmatch(text):
        raise CannotRun(f"{where}: expected 64 hex digits, got {text!r}")
    public_key = bytes.fromhex(text)
    if not is_usable_public_key(public_key):
        raise CannotRun(f"{where}: not a usable Ed25519 public key "
                        "(non-canonical encoding or small order)")
    return public_key


def parse_trusted_keys_file(path: str) -> list[TrustedKey]:
    """§9.2. Spec gap: blanks (spaces, tabs) before the first and after the last field of a
    key line are allowed, as they are on blank and comment lines."""
    try:
        text = read_file(path).decode("utf-8")
    except UnicodeDecodeError:
        raise CannotRun(f"{path}: not UTF-8") from None
    keys = []
    for number, line in enumerate(text.split("\n"), start=1):
        line = line.removesuffix("\r").strip(_BLANKS)
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{number}"
        fields = _FIELD_SEPARATOR_RE.split(line)
        if len(fields) > 2 or (len(fields) == 2 and fields[1] not in KEY_STATUSES):
            raise CannotRun(f"{where}: expected '<64 hex digits> [active|revoked]', "
                            f"got {line!r}")
        revoked = len(fields) == 2 and KEY_STATUSES[fields[1]]
        keys.append(TrustedKey(parse_public_key_hex(fields[0], where), revoked))
    return keys


def build_trusted_set(keys: list[TrustedKey]) -> dict[bytes, TrustedKey]:
    """Index by record key id. A key listed more than once (on the command line, in the file
    or both) is revoked if any listing revokes it (§5, §9.2)."""
    trusted: dict[bytes, TrustedKey] = {}
    for key in keys:
        earlier = trusted.get(key.key_id)
        revoked = key.revoked or (earlier is not None and earlier.revoked)
        trusted[key.key_id] = TrustedKey(key.public_key, revoked)
    return trusted


# ---------------------------------------------------------------------------------------------
# Blobs (§2.3, §6)
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BlobStore:
    directory: str

    def check(self, blob: BlobDescriptor) -> str | None:
        """The §5 step-8 code for this descriptor, or None. A blobs/ entry (or blobs/ itself)
        that is not a regular file (folder) raises NotRegular; one that cannot be read is
        `io_error`: CannotRun. The length (from the file's metadata) is compared before the
        content is hashed."""
        try:
            mode = os.lstat(self.directory).st_mode
        except FileNotFoundError:
            return BLOB_MISSING
        except OSError as e:
            raise _io_error(self.directory, e) from None
        if not stat.S_ISDIR(mode):
            raise NotRegular(f"blobs is {describe_mode(mode)}, not a directory")
        path = os.path.join(self.directory, blob.blake3.hex())
        opened = open_bundle_file(path)
        if opened is None:
            return BLOB_MISSING
        fd, size = opened
        if size != blob.length:
            os.close(fd)
            return BLOB_LENGTH_MISMATCH
        hasher = blake3.blake3()
        length = 0
        try:
            with os.fdopen(fd, "rb") as f:
                while chunk := f.read(1 << 20):
                    length += len(chunk)
                    if length > blob.length:
                        return BLOB_LENGTH_MISMATCH
                    hasher.update(chunk)
        except OSError as e:
            raise _io_error(path, e) from None
        if length != blob.length:
            return BLOB_LENGTH_MISMATCH
        if hasher.digest() != blob.blake3:
            return BLOB_HASH_MISMATCH
        return None


# ---------------------------------------------------------------------------------------------
# Chain verification (§5)
# ---------------------------------------------------------------------------------------------

@dataclass
class ChainState:
    trusted: dict[bytes, TrustedKey]
    records: list[Record] = field(default_factory=list)            # accepted, in order
    by_sequence: dict[int, bytes] = field(default_factory=dict)    # sequence -> raw record
    current_key_id: bytes | None = None                            # the key in force
    introduced: dict[bytes, bytes] = field(default_factory=dict)   # key id -> public key
    retired_at: dict[bytes, int] = field(default_factory=dict)     # key id -> rotation seq

    @property
    def expected_sequence(self) -> int:
        return self.records[-1].sequence + 1 if self.records else 0

    @property
    def previous(self) -> Record | None:
        return self.records[-1] if self.records else None

    def public_key(self, key_id: bytes) -> bytes | None:
        if key_id in self.trusted:
            return self.trusted[key_id].public_key
        return self.introduced.get(key_id)

    def is_revoked(self, key_id: bytes) -> bool:
        trusted = self.trusted.get(key_id)
        return trusted is not None and trusted.revoked

    def signer_keys(self) -> dict[bytes, bytes]:
        """Key id -> public key of every key that signed an accepted record, in order of
        first use."""
        keys: dict[bytes, bytes] = {}
        for record in self.records:
            keys.setdefault(record.key_id, self.public_key(record.key_id))
        return keys

    def accept(self, record: Record) -> None:
        """Take a record that passed every check. A key rotation retires its signer (the key
        in force) and makes the payload key the key in force (§2.2)."""
        if record.kind == KIND_KEY_ROTATION:
            new_key_id = record_key_id(record.payload)
            self.retired_at[record.key_id] = record.sequence
            self.introduced[new_key_id] = record.payload
            self.current_key_id = new_key_id
        elif self.current_key_id is None:
            self.current_key_id = record.key_id
        self.records.append(record)
        self.by_sequence[record.sequence] = record.raw


def _check_sequence(state: ChainState, record: Record) -> tuple[str | None, bool]:
    """Step 3. Returns (failure code, is_equivocation_candidate)."""
    if not state.records:
        return (None if record.sequence == 0 else WRONG_GENESIS), False
    expected = state.expected_sequence
    if record.sequence == expected:
        return None, False
    if record.sequence > expected:
        return SEQUENCE_GAP, False
    if record.raw == state.by_sequence.get(record.sequence):
        return SEQUENCE_REGRESSION, False
    return None, True


def _check_key(state: ChainState, record: Record, is_next: bool) -> str | None:
    """Step 4 (4c only for the expected next record; any trusted active key may sign the
    genesis record, which is when no key is in force yet)."""
    key_id = record.key_id
    if key_id not in state.trusted and key_id not in state.introduced:
        return UNKNOWN_KEY
    if state.is_revoked(key_id):
        return REVOKED_KEY
    retired = state.retired_at.get(key_id)
    if retired is not None and retired < record.sequence:
        return REVOKED_KEY
    if is_next and state.current_key_id is not None and key_id != state.current_key_id:
        return UNKNOWN_KEY
    return None


def rotation_problem(state: ChainState, record: Record) -> str | None:
    """§2.2: what makes a key_rotation record `malformed` once steps 1-4 passed. The record's
    signer is the key in force (step 4c).
    Spec gap: checked right after step 4, before the signature (step 5), and only for the
    expected next record: an equivocating record runs steps 4-5 only, then is reported as
    `equivocation`."""
    if record.kind != KIND_KEY_ROTATION:
        return None
    if not is_usable_public_key(record.payload):
        return "key_rotation to an unusable key (non-canonical encoding or small order)"
    new_key_id = record_key_id(record.payload)
    if new_key_id == record.key_id:
        return "key_rotation to the key already in force"
    if new_key_id in state.retired_at:
        return "key_rotation to a key retired earlier in the chain"
    return None


def _check_links(state: ChainState, record: Record) -> str | None:
    """Steps 6 and 7."""
    previous = state.previous
    if record.sequence == 0:
        if record.prev_hash != ZERO_HASH:
            return WRONG_GENESIS
    elif previous is None or record.prev_hash != previous.hash:
        return PREV_HASH_MISMATCH
    if previous is not None and record.timestamp_ms < previous.timestamp_ms:
        return TIMESTAMP_REGRESSION
    return None


def _check_blobs(record: Record, blobs: BlobStore) -> str | None:
    """Step 8, descriptor by descriptor."""
    for blob in record.blobs:
        code = blobs.check(blob)
        if code is not None:
            return code
    return None


def check_record(state: ChainState, record: Record, blobs: BlobStore) -> Failure | None:
    """Steps 2-8 of §5 for a decoded record, in order; the first failure."""
    def fail(code: str, detail: str = "") -> Failure:
        return Failure(code, len(state.records), record.sequence, detail)

    if state.records and record.device_id != state.records[0].device_id:
        return fail(DEVICE_MISMATCH)
    code, equivocating = _check_sequence(state, record)
    if code is not None:
        return fail(code)
    code = _check_key(state, record, is_next=not equivocating)
    if code is not None:
        return fail(code)
    if not equivocating:
        problem = rotation_problem(state, record)
        if problem is not None:
            return fail(MALFORMED, problem)
    if not ed25519_verify(state.public_key(record.key_id), record.signed_message,
                          record.signature):
        return fail(BAD_SIGNATURE)
    if equivocating:
        return fail(EQUIVOCATION)
    code = _check_links(state, record) or _check_blobs(record, blobs)
    return fail(code) if code is not None else None


def verify_chain(stream: bytes, state: ChainState, blobs: BlobStore) -> Failure | None:
    """§5 over the whole stream; the index of a failure is the number of records accepted."""
    frames = iter_frames(stream)
    while True:
        index = len(state.records)
        try:
            frame = next(frames, None)
            if frame is None:
                break
            record = decode_record(frame)
        except DecodeError as e:
            return Failure(e.code, None if e.in_header else index, None, e.detail)
        try:
            failure = check_record(state, record, blobs)
        except NotRegular as e:
            return Failure(NON_REGULAR_FILE, index, record.sequence, str(e))
        if failure is not None:
            return failure
        state.accept(record)
    if not state.records:
        return Failure(EMPTY_CHAIN, 0, None)
    return None


# ---------------------------------------------------------------------------------------------
# Merkle tree (§7, RFC 6962)
# ---------------------------------------------------------------------------------------------

def merkle_leaf_hash(data: bytes) -> bytes:
    return sha256(b"\x00" + data)


def merkle_root(leaf_hashes: list[bytes]) -> bytes:
    n = len(leaf_hashes)
    if n == 0:
        return sha256(b"")
    if n == 1:
        return leaf_hashes[0]
    k = 1
    while k * 2 < n:
        k *= 2
    return sha256(b"\x01" + merkle_root(leaf_hashes[:k]) + merkle_root(leaf_hashes[k:]))


def records_root(records: list[Record]) -> bytes:
    return merkle_root([merkle_leaf_hash(r.hash) for r in records])


# ---------------------------------------------------------------------------------------------
# Signed note (§8.1) and checkpoint (§8.2)
# ---------------------------------------------------------------------------------------------

MAX_NOTE_LEN = 65536
MAX_NOTE_SIGNATURES = 100
EM_DASH_SPACE = "\u2014 "
ED25519_NOTE_SIG_LEN = 4 + 64

# Characters with the Unicode White_Space property (§8.1 key names).
_WHITE_SPACE = frozenset("\t\n\v\f\r \x85\xa0\u1680\u2000\u2001\u2002\u2003\u2004\u2005\u2006"
                         "\u2007\u2008\u2009\u200a\u2028\u2029\u202f\u205f\u3000")


@dataclass(frozen=True)
class NoteSignature:
    name: str
    key_id: bytes       # 4 bytes
    value: bytes        # everything after the key ID (64 bytes for Ed25519)


@dataclass(frozen=True)
class SignedNote:
    text: bytes         # the signed bytes: every text line including its final 0x0A
    signatures: tuple[NoteSignature, ...]


@dataclass(frozen=True)
class Checkpoint:
    origin: str
    size: int
    root_hash: bytes
    extensions: tuple[str, ...]


def decode_base64_canonical(text: str) -> bytes | None:
    """RFC 4648 §4 with padding; rejects any non-canonical spelling (§1)."""
    try:
        value = base64.b64decode(text.encode("ascii"), validate=True)
    except (ValueError, binascii.Error, UnicodeEncodeError):
        return None
    if base64.b64encode(value).decode("ascii") != text:
        return None
    return value


def _is_control(c: str) -> bool:
    return unicodedata.category(c) == "Cc"


def is_valid_key_name(name: str) -> bool:
    return bool(name) and not any(c in _WHITE_SPACE or c == "+" or _is_control(c) for c in name)


def _parse_signature_line(line: str) -> NoteSignature | None:
    """`— <name> <base64>`: the name ends at the first space after the dash; the rest must be
    exactly one canonical base64 value (so a second space or anything after it fails)."""
    if not line.startswith(EM_DASH_SPACE):
        return None
    name, space, encoded = line[len(EM_DASH_SPACE):].partition(" ")
    if not space or not is_valid_key_name(name):
        return None
    value = decode_base64_canonical(encoded)
    if value is None or len(value) < 5:
        return None
    return NoteSignature(name=name, key_id=value[:4], value=value[4:])


def parse_signed_note(raw: bytes) -> SignedNote | None:
    if len(raw) > MAX_NOTE_LEN or not raw.endswith(b"\n"):
        return None
    if any(b < 0x20 and b != 0x0A for b in raw):
        return None
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError:
        return None
    split = raw.rfind(b"\n\n")
    if split < 0:
        return None
    text, signature_block = raw[:split + 1], raw[split + 2:]
    if not signature_block:
        return None
    lines = signature_block.decode("utf-8")[:-1].split("\n")
    if len(lines) > MAX_NOTE_SIGNATURES:
        return None
    signatures = []
    seen = set()
    for line in lines:
        signature = _parse_signature_line(line)
        if signature is None or (signature.name, signature.key_id) in seen:
            return None
        seen.add((signature.name, signature.key_id))
        signatures.append(signature)
    return SignedNote(text=text, signatures=tuple(signatures))


_TREE_SIZE_RE = re.compile(r"0|[1-9][0-9]*")
_U64_MAX = 2**64 - 1


def parse_checkpoint(text_bytes: bytes) -> Checkpoint | None:
    if len(text_bytes) > MAX_NOTE_LEN or not text_bytes.endswith(b"\n"):
        return None
    try:
        text = text_bytes.decode("utf-8")
    except UnicodeDecodeError:
        return None
    lines = text[:-1].split("\n")
    if len(lines) < 3 or any(line == "" for line in lines):
        return None
    if any(_is_control(c) for line in lines for c in line):
        return None
    origin, size_text, root_text, *extensions = lines
    if not _TREE_SIZE_RE.fullmatch(size_text) or int(size_text) > _U64_MAX:
        return None
    root_hash = decode_base64_canonical(root_text)
    if root_hash is None or len(root_hash) != HASH_LEN:
        return None
    return Checkpoint(origin=origin, size=int(size_text), root_hash=root_hash,
                      extensions=tuple(extensions))


def verify_note(note: SignedNote, name: str, public_keys: list[bytes]) -> bool:
    """§8.1 `verify_note` with the verifiers `(name, key)` for each key: every signature line
    that matches a verifier must be 68 bytes and valid, and at least one must match. Lines
    of other names or key IDs are ignored."""
    verifiers: dict[bytes, set[bytes]] = {}
    for public_key in public_keys:
        verifiers.setdefault(note_key_id(name, public_key), set()).add(public_key)
    verified = False
    for signature in note.signatures:
        candidates = verifiers.get(signature.key_id) if signature.name == name else None
        if not candidates:
            continue
        if len(candidates) != 1:
            return False  # ambiguous_verifier
        (public_key,) = candidates
        if len(signature.key_id) + len(signature.value) != ED25519_NOTE_SIG_LEN:
            return False
        if not ed25519_verify(public_key, note.text, signature.value):
            return False
        verified = True
    return verified


def checkpoint_key_name(device_id: str) -> str:
    return f"edgesentry/device/{device_id}"


def key_in_force(state: ChainState, sequence: int) -> bytes | None:
    """The key id in force for record `sequence` (the genesis key, then each rotation's new key
    from the record after the rotation on); the current key beyond the chain."""
    key_id = None
    for record in state.records:
        if record.sequence > sequence:
            break
        if key_id is None:
            key_id = record.key_id
        if record.kind == KIND_KEY_ROTATION:
            if record.sequence >= sequence:
                break
            key_id = record_key_id(record.payload)
    else:
        key_id = state.current_key_id
    return key_id


def checkpoint_signer_keys(state: ChainState, size: int) -> list[bytes]:
    """§5: the keys that may sign a checkpoint of `size` records: the key in force for record
    size - 1 and the key in force for record size (they differ when record size - 1 is a
    rotation), unless the trusted set revokes them."""
    keys: list[bytes] = []
    for seq in (max(size - 1, 0), size):
        key_id = key_in_force(state, seq)
        if key_id is None or state.is_revoked(key_id):
            continue
        key = state.public_key(key_id)
        if key is not None and key not in keys:
            keys.append(key)
    return keys


def read_checkpoint_file(path: str) -> bytes | None:
    """At most MAX_NOTE_LEN + 1 bytes (enough to see the note is too long), or None when the
    file is missing or unreadable (`checkpoint_missing`, §5); NotRegular when it is not a
    regular file (`non_regular_file`)."""
    try:
        return read_bundle_file(path, MAX_NOTE_LEN + 1)
    except CannotRun:
        return None


@dataclass(frozen=True)
class CheckpointResult:
    failure: Failure | None
    checkpoint: Checkpoint | None = None


def verify_bundle_checkpoint(path: str, state: ChainState) -> CheckpointResult:
    """The checkpoint checks of §5, after a valid chain; failures have index and sequence
    null."""
    def fail(code: str, detail: str = "") -> CheckpointResult:
        return CheckpointResult(Failure(code, None, None, detail))

    try:
        raw = read_checkpoint_file(path)
    except NotRegular as e:
        return fail(NON_REGULAR_FILE, str(e))
    if raw is None:
        return fail(CHECKPOINT_MISSING)
    note = parse_signed_note(raw)
    if note is None:
        return fail(CHECKPOINT_INVALID, "not a valid UTF-8 signed note")
    checkpoint = parse_checkpoint(note.text)
    if checkpoint is None:
        return fail(CHECKPOINT_INVALID, "note text is not a valid checkpoint")
    name = checkpoint_key_name(state.records[0].device_id)
    if checkpoint.origin != name:
        return fail(CHECKPOINT_INVALID, f"origin {checkpoint.origin!r}, expected {name!r}")
    if not verify_note(note, name, checkpoint_signer_keys(state, checkpoint.size)):
        return fail(CHECKPOINT_INVALID, "no valid signature by a chain key or trusted key")
    if checkpoint.size > len(state.records):
        return fail(RECORDS_WITHHELD, f"checkpoint commits to {checkpoint.size} records, "
                                      f"the bundle holds {len(state.records)}")
    if checkpoint.size == 0:
        return fail(CHECKPOINT_MISMATCH, "checkpoint of size 0")
    if records_root(state.records[:checkpoint.size]) != checkpoint.root_hash:
        return fail(CHECKPOINT_MISMATCH)
    return CheckpointResult(None, checkpoint)


# ---------------------------------------------------------------------------------------------
# Bundle (§6)
# ---------------------------------------------------------------------------------------------

# ---------------------------------------------------------------------------------------------
# Later checkpoints and receipts (§5.2)
# ---------------------------------------------------------------------------------------------

MAX_RECEIPT_LEN = 1 << 20
DEFAULT_WITNESS_NAME = "edgesentry/cloud"


@dataclass(frozen=True)
class LaterCheckpoint:
    source: str
    note: bytes


def read_later_checkpoint(path: str) -> LaterCheckpoint:
    """§5.2: a signed checkpoint note, or the cloud's receipt (a JSON object whose string field
    `checkpoint` is the note). The caller's own file: a link is followed, but it must be a
    regular file of at most 1 MiB; anything else is CannotRun."""
    if not is_regular_file(path):
        raise CannotRun(f"--checkpoint {path} is missing or not a regular file")
    raw = read_file(path, MAX_RECEIPT_LEN + 1)
    if len(raw) > MAX_RECEIPT_LEN:
        raise CannotRun(f"--checkpoint {path}: more than {MAX_RECEIPT_LEN} bytes")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise CannotRun(f"--checkpoint {path}: not UTF-8") from None
    if text.lstrip().startswith("{"):
        try:
            receipt = json.loads(text)
        except ValueError as e:
            raise CannotRun(f"--checkpoint {path}: receipt is not JSON ({e})") from None
        note = receipt.get("checkpoint") if isinstance(receipt, dict) else None
        if not isinstance(note, str):
            raise CannotRun(f"--checkpoint {path}: receipt has no string field 'checkpoint'")
        return LaterCheckpoint(path, note.encode("utf-8"))
    return LaterCheckpoint(path, raw)


def parse_witness_key(spec: str) -> tuple[str, bytes]:
    """`[NAME=]HEX`, split at the last `=`; the name defaults to edgesentry/cloud."""
    name, _, hex_key = spec.rpartition("=")
    name = name or DEFAULT_WITNESS_NAME
    if not is_valid_key_name(name):
        raise CannotRun(f"--witness-key {spec}: not a valid key name {name!r}")
    return name, parse_public_key_hex(hex_key, f"--witness-key {spec}")


def check_later_checkpoint(later: LaterCheckpoint, state: ChainState,
                           witnesses: list[tuple[str, bytes]]) -> Failure | int:
    """The tree size when the bundle is consistent with it; a Failure (index and sequence
    null) when the bundle withholds records it covers or holds another history; CannotRun
    when it does not verify (it is the caller's input)."""
    src = later.source
    note = parse_signed_note(later.note)
    checkpoint = parse_checkpoint(note.text) if note is not None else None
    if checkpoint is None:
        raise CannotRun(f"--checkpoint {src}: not a signed checkpoint")
    name = checkpoint_key_name(state.records[0].device_id)
    if checkpoint.origin != name or not verify_note(note, name, checkpoint_signer_keys(state, checkpoint.size)):
        raise CannotRun(f"--checkpoint {src}: not a checkpoint of {name!r} signed by a trusted "
                        "key or a key of the bundle's chain")
    if witnesses:
        names = {n for n, _ in witnesses}
        if not any(verify_note(note, n, [k for m, k in witnesses if m == n]) for n in names):
            raise CannotRun(f"--checkpoint {src}: no valid signature by a --witness-key")
    if checkpoint.size > len(state.records):
        return Failure(RECORDS_WITHHELD, None, None,
                       f"the later checkpoint {src} commits to {checkpoint.size} records, "
                       f"the bundle holds {len(state.records)}")
    if checkpoint.size == 0:
        return Failure(CHECKPOINT_MISMATCH, None, None, f"{src}: checkpoint of size 0")
    if records_root(state.records[:checkpoint.size]) != checkpoint.root_hash:
        return Failure(CHECKPOINT_MISMATCH, None, None,
                       f"the later checkpoint {src} commits to another history")
    return checkpoint.size


# ---------------------------------------------------------------------------------------------
# The bundle's unsigned parts and layout (§6)
# ---------------------------------------------------------------------------------------------

README_LEN = 1236
README_BLAKE3 = "82539c5c8a0d19851864f29ab419d25a4bd5d6b6dbd93e8bb80e350f0ebe4922"
MANIFEST_FORMAT = "edgesentry-evidence-bundle"
MANIFEST_VERSION = 1
MANIFEST_NOTE = "informational only; eds-verify trusts only the keys given on its command line"
MANIFEST_FIELDS = ("format", "version", "records", "public_keys", "note")
MAX_MANIFEST_LEN = 1 << 20
BUNDLE_FILES = ("README.txt", "checkpoint.txt", "manifest.json", "records.bin")
BUNDLE_DIRS = ("blobs", "keys")
_LOWER_HEX_RE = re.compile(rb"[0-9a-f]+")


def _lower_hex(name: bytes, length: int) -> bool:
    return len(name) == length and _LOWER_HEX_RE.fullmatch(name) is not None


def _entries(directory: str) -> list[tuple[bytes, int]]:
    """(name, lstat mode) of each entry, sorted by name byte-wise."""
    try:
        names = sorted(os.listdir(os.fsencode(directory)))
        return [(n, os.lstat(os.path.join(os.fsencode(directory), n)).st_mode) for n in names]
    except OSError as e:
        raise _io_error(directory, e) from None


def _check_manifest(raw: bytes, state: ChainState, allowed: list[bytes]) -> list[bytes] | str:
    """The keys manifest.json lists, or why it contradicts the chain."""
    try:
        manifest = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, ValueError) as e:
        return f"not JSON ({e})"
    if not isinstance(manifest, dict):
        return "not a JSON object"
    for k in manifest:
        if k not in MANIFEST_FIELDS:
            return f"unknown field {k!r}"
    for k in MANIFEST_FIELDS:
        if k not in manifest:
            return f"no field {k!r}"
    def is_int(v: object) -> bool:
        return type(v) is int
    if manifest["format"] != MANIFEST_FORMAT:
        return f"format is {manifest['format']!r}"
    if not is_int(manifest["version"]) or manifest["version"] != MANIFEST_VERSION:
        return f"version is {manifest['version']!r}"
    if not is_int(manifest["records"]) or manifest["records"] != len(state.records):
        return f"states {manifest['records']!r} records, the chain holds {len(state.records)}"
    if manifest["note"] != MANIFEST_NOTE:
        return "note is not the fixed text"
    if not isinstance(manifest["public_keys"], list):
        return "public_keys is not an array"
    keys: list[bytes] = []
    for entry in manifest["public_keys"]:
        if not isinstance(entry, str) or not _lower_hex(entry.encode(), 64):
            return f"public_keys entry {entry!r} is not 64 lower-case hex digits"
        key = bytes.fromhex(entry)
        if key not in allowed:
            return f"lists key {entry}, which signed no record and is not the key in force"
        if key in keys:
            return f"lists key {entry} twice"
        keys.append(key)
    for key in state.signer_keys().values():
        if key not in keys:
            return f"does not list key {key.hex()}, which signed records"
    return keys


def check_layout(bundle: str, state: ChainState) -> Failure | None:
    """§6 after the evidence verified, in this order: top-level entries (byte order of names),
    README.txt, manifest.json, keys/ (byte order) and its agreement with the manifest, blobs/
    (byte order). Failures have index and sequence null."""
    def fail(code: str, detail: str) -> Failure:
        return Failure(code, None, None, detail)

    for name, mode in _entries(bundle):
        text = name.decode("utf-8", "replace")
        if name.decode("utf-8", "replace") in BUNDLE_FILES and name.isascii():
            if not stat.S_ISREG(mode):
                return fail(NON_REGULAR_FILE, f"{text} is {describe_mode(mode)}")
        elif name.isascii() and text in BUNDLE_DIRS:
            if not stat.S_ISDIR(mode):
                return fail(NON_REGULAR_FILE, f"{text} is {describe_mode(mode)}, not a directory")
        else:
            return fail(UNKNOWN_FILE, f"{text!r} is not part of an evidence bundle")
    try:
        readme = read_bundle_file(os.path.join(bundle, "README.txt"), README_LEN + 1)
        if readme is not None and (len(readme) != README_LEN
                                   or blake3_hash(readme).hex() != README_BLAKE3):
            return fail(README_MISMATCH, "README.txt is not the fixed text")
        allowed = list(state.signer_keys().values())
        current = state.public_key(state.current_key_id)
        if current not in allowed:
            allowed.append(current)
        raw = read_bundle_file(os.path.join(bundle, "manifest.json"), MAX_MANIFEST_LEN + 1)
    except NotRegular as e:
        return fail(NON_REGULAR_FILE, str(e))
    manifest_keys = None
    if raw is not None:
        if len(raw) > MAX_MANIFEST_LEN:
            return fail(MANIFEST_MISMATCH, "manifest.json larger than 1 MiB")
        checked = _check_manifest(raw, state, allowed)
        if isinstance(checked, str):
            return fail(MANIFEST_MISMATCH, f"manifest.json: {checked}")
        manifest_keys = checked
    listed: list[bytes] = []
    keys_dir = os.path.join(bundle, "keys")
    if os.path.isdir(keys_dir) and not os.path.islink(keys_dir):
        for name, _ in _entries(keys_dir):
            rel = "keys/" + name.decode("utf-8", "replace")
            if not (name.endswith(b".pub") and _lower_hex(name[:-4], 32)):
                return fail(UNKNOWN_FILE, f"{rel!r} is not part of an evidence bundle")
            try:
                content = read_bundle_file(os.path.join(keys_dir, name.decode()), 66)
            except NotRegular as e:
                return fail(NON_REGULAR_FILE, str(e))
            if content is None:
                continue
            key = bytes.fromhex(content[:64].decode()) \
                if len(content) == 65 and content.endswith(b"\n") and _lower_hex(content[:64], 64) \
                else None
            if key is None or key not in allowed:
                return fail(KEY_FILE_MISMATCH, f"{rel} does not hold a key of the chain")
            if record_key_id(key).hex().encode() != name[:-4]:
                return fail(KEY_FILE_MISMATCH, f"{rel} is not named by its key's id")
            listed.append(key)
    if manifest_keys is not None and set(manifest_keys) != set(listed):
        return fail(KEY_FILE_MISMATCH, "keys/ and manifest.json public_keys differ")
    referenced = {b.blake3 for r in state.records for b in r.blobs}
    blobs_dir = os.path.join(bundle, "blobs")
    if os.path.isdir(blobs_dir) and not os.path.islink(blobs_dir):
        for name, _ in _entries(blobs_dir):
            if not (_lower_hex(name, 64) and bytes.fromhex(name.decode()) in referenced):
                return fail(UNKNOWN_FILE, f"blobs/{name.decode('utf-8', 'replace')!r} is not "
                                          "referenced by any record")
    return None


@dataclass(frozen=True)
class Verdict:
    failure: Failure | None
    state: ChainState
    checkpoint: Checkpoint | None
    chain_valid: bool = True
    later_sizes: tuple[int, ...] = ()

    @property
    def valid(self) -> bool:
        return self.failure is None


def verify_bundle(bundle: str, trusted_keys: list[TrustedKey],
                  later: list[LaterCheckpoint] | None = None,
                  witnesses: list[tuple[str, bytes]] | None = None) -> Verdict:
    if not trusted_keys:
        raise CannotRun("no trusted key given (--pubkey or --trusted-keys)")
    if not os.path.isdir(bundle):
        raise CannotRun(f"{bundle} is not a directory")
    state = ChainState(trusted=build_trusted_set(trusted_keys))
    records_path = os.path.join(bundle, "records.bin")
    try:
        opened = open_bundle_file(records_path)
    except NotRegular as e:
        return Verdict(Failure(NON_REGULAR_FILE, None, None, str(e)), state, None, False)
    if opened is None:
        raise CannotRun(f"{records_path} is missing")
    fd, size = opened
    try:
        with os.fdopen(fd, "rb") as f:
            stream = f.read(size)
    except OSError as e:
        raise _io_error(records_path, e) from None
    failure = verify_chain(stream, state, BlobStore(os.path.join(bundle, "blobs")))
    if failure is not None:
        return Verdict(failure, state, None, False)
    result = verify_bundle_checkpoint(os.path.join(bundle, "checkpoint.txt"), state)
    if result.failure is not None:
        return Verdict(result.failure, state, None)
    sizes = []
    for cp in later or []:
        checked = check_later_checkpoint(cp, state, witnesses or [])
        if isinstance(checked, Failure):
            return Verdict(checked, state, result.checkpoint)
        sizes.append(checked)
    return Verdict(check_layout(bundle, state), state, result.checkpoint, True, tuple(sizes))


# ---------------------------------------------------------------------------------------------
# Command line and output (§11)
# ---------------------------------------------------------------------------------------------

def verdict_json(verdict: Verdict) -> dict:
    """§11. `device_id` and `records_verified` are always given; the head, Merkle root,
    checkpoint size and signing keys only when valid (null and [] otherwise).
    `device_id` is set once the whole chain verified (null for a chain failure, §11);
    `signing_keys` lists the public keys (64 hex digits) that signed records."""
    state = verdict.state
    failure = verdict.failure
    valid = failure is None
    head = state.records[-1] if valid else None
    return {
        "valid": valid,
        "device_id": state.records[0].device_id if verdict.chain_valid else None,
        "records_verified": len(state.records),
        "head_sequence": head.sequence if head else None,
        "head_hash": head.hash.hex() if head else None,
        "merkle_root": records_root(state.records).hex() if valid else None,
        "checkpoint_size": verdict.checkpoint.size if valid else None,
        "later_checkpoint_sizes": list(verdict.later_sizes) if valid else [],
        "signing_keys": [k.hex() for k in state.signer_keys().values()] if valid else [],
        "failure": None if valid else {
            "code": failure.code, "index": failure.index, "sequence": failure.sequence,
            "message": failure.message,
        },
    }


def verdict_text(verdict: Verdict) -> str:
    failure = verdict.failure
    state = verdict.state
    if failure is None:
        return (f"VALID: {len(state.records)} records of device {state.records[0].device_id}, "
                f"head sequence {state.records[-1].sequence}, "
                f"checkpoint size {verdict.checkpoint.size}")
    where = []
    if failure.index is not None:
        where.append(f"record index {failure.index}")
    if failure.sequence is not None:
        where.append(f"sequence {failure.sequence}")
    location = f" at {', '.join(where)}" if where else ""
    return f"INVALID: {failure.code}{location} ({failure.message})"


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="eds_verify.py",
        description="Verify an EdgeSentry evidence bundle (docs/formats.md, format version 1).")
    parser.add_argument("bundle", help="the evidence bundle directory")
    parser.add_argument("--pubkey", action="append", default=[], metavar="HEX",
                        help="a trusted, active Ed25519 public key (64 hex digits); repeatable")
    parser.add_argument("--trusted-keys", metavar="FILE",
                        help="trusted-keys file: '<64 hex> [active|revoked]' per line (§9.2)")
    parser.add_argument("--checkpoint", action="append", default=[], metavar="FILE",
                        help="a later checkpoint or the cloud's receipt (§5.2); repeatable")
    parser.add_argument("--witness-key", action="append", default=[], metavar="[NAME=]HEX",
                        help="a witness (cloud) key every --checkpoint must be signed by")
    parser.add_argument("--json", action="store_true",
                        help="print the verdict as one line of JSON (§11)")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        keys = [TrustedKey(parse_public_key_hex(h, "--pubkey"), revoked=False)
                for h in args.pubkey]
        if args.trusted_keys:
            keys += parse_trusted_keys_file(args.trusted_keys)
        witnesses = [parse_witness_key(w) for w in args.witness_key]
        later = [read_later_checkpoint(p) for p in args.checkpoint]
        verdict = verify_bundle(args.bundle, keys, later, witnesses)
    except CannotRun as e:
        if args.json:
            print(json.dumps({"valid": None, "error": str(e)}))
        else:
            print(f"eds_verify: cannot verify: {e}", file=sys.stderr)
        return EXIT_CANNOT_RUN
    print(json.dumps(verdict_json(verdict)) if args.json else verdict_text(verdict))
    return EXIT_VALID if verdict.valid else EXIT_INVALID


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BrokenPipeError:  # e.g. piped into `head`: the verdict could not be printed
        sys.exit(EXIT_CANNOT_RUN)
