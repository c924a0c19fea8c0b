"""The navifleet envelope and the bincode-2 primitives its bodies use, written from the Rust
definitions (`protocol/src/envelope.rs`, bincode 2.0.1 `config::standard()` through serde;
docs/protocol.md §2 lists every rule).

Envelope: ``b"NF"`` · protocol version (u16 LE) · message kind (u16 LE) · body length (u32 LE) ·
body. Body rules used by the environment messages:

* ``u8``: one byte; ``bool``: one byte, 0 or 1 (anything else is an error);
* ``u16``/``u32``/``u64``: varint: below 251 one byte, else a marker (251: u16, 252: u32,
  253: u64) and the value little-endian; writers use the smallest form, readers accept a wider
  one that fits the type (as bincode does);
* ``f64``: 8 bytes IEEE 754 little-endian;
* ``str``: varint byte length, then UTF-8; ``bytes`` (serde_bytes): varint length, then bytes;
* ``Option``: tag 0 (None) or 1 (Some) then the value; enum: variant index as a varint u32,
  then the variant's fields; struct: fields in order; ``[f64; 2]``: two f64, no length.

Every reader error is a :class:`DecodeError`; nothing here trusts a length before checking it
against the bytes that are actually there.
"""

import struct

MAGIC = b"NF"
PROTOCOL_VERSION = 1
HEADER_LEN = 10

#: Body limits of the size classes (``kind::SizeClass``).
CONTROL_LIMIT = 64 << 10
DOCUMENT_LIMIT = 4 << 20
BULK_LIMIT = 64 << 20

_U16_MARK, _U32_MARK, _U64_MARK = 251, 252, 253


class DecodeError(ValueError):
    """Bytes that are not a valid navifleet message (the message says why)."""


class UnsupportedVersion(DecodeError):
    """An envelope of another protocol version: no best-effort decode is attempted."""

    def __init__(self, got):
        side = "this node" if got > PROTOCOL_VERSION else "the peer"
        super().__init__(
            f"peer speaks navifleet protocol v{got}, this build supports v{PROTOCOL_VERSION}: upgrade {side}")
        self.got = got


class Writer:
    """Appends bincode-2 values to a buffer."""

    def __init__(self):
        self.buf = bytearray()

    def u8(self, v):
        if not 0 <= v <= 0xFF:
            raise ValueError(f"u8 out of range: {v}")
        self.buf.append(v)

    def bool(self, v):
        self.buf.append(1 if v else 0)

    def varint(self, v, bits=64):
        if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < (1 << bits):
            raise ValueError(f"u{bits} out of range: {v!r}")
        if v < _U16_MARK:
            self.buf.append(v)
        elif v <= 0xFFFF:
            self.buf.append(_U16_MARK)
            self.buf += struct.pack("<H", v)
        elif v <= 0xFFFF_FFFF:
            self.buf.append(_U32_MARK)
            self.buf += struct.pack("<I", v)
        else:
            self.buf.append(_U64_MARK)
            self.buf += struct.pack("<Q", v)

    def u32(self, v):
        self.varint(v, 32)

    def u64(self, v):
        self.varint(v, 64)

    def f64(self, v):
        self.buf += struct.pack("<d", float(v))

    def str(self, v):
        data = v.encode("utf-8")
        self.u64(len(data))
        self.buf += data

    def bytes(self, v):
        self.u64(len(v))
        self.buf += v

    def option(self, v, write):
        if v is None:
            self.buf.append(0)
        else:
            self.buf.append(1)
            write(v)

    def seq(self, items, write):
        self.u64(len(items))
        for item in items:
            write(item)


class Reader:
    """Reads bincode-2 values from ``data``, never past its end."""

    def __init__(self, data):
        self.data = memoryview(data)
        self.pos = 0

    def _take(self, n):
        if n > len(self.data) - self.pos:
            raise DecodeError(f"need {n} more bytes at offset {self.pos}, have {len(self.data) - self.pos}")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out

    def u8(self):
        return self._take(1)[0]

    def bool(self):
        b = self.u8()
        if b > 1:
            raise DecodeError(f"invalid bool {b} at offset {self.pos - 1}")
        return b == 1

    def varint(self, bits=64):
        first = self.u8()
        if first < _U16_MARK:
            return first
        widths = {_U16_MARK: (16, "<H", 2), _U32_MARK: (32, "<I", 4), _U64_MARK: (64, "<Q", 8)}
        if first not in widths or widths[first][0] > bits:
            raise DecodeError(f"invalid varint marker {first} for a u{bits} at offset {self.pos - 1}")
        _, fmt, n = widths[first]
        return struct.unpack(fmt, self._take(n))[0]

    def u32(self):
        return self.varint(32)

    def u64(self):
        return self.varint(64)

    def f64(self):
        return struct.unpack("<d", self._take(8))[0]

    def str(self):
        n = self.u64()
        raw = bytes(self._take(n))
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise DecodeError(f"invalid UTF-8 in a string: {e}") from None

    def bytes(self):
        return bytes(self._take(self.u64()))

    def option(self, read):
        tag = self.u8()
        if tag == 0:
            return None
        if tag == 1:
            return read()
        raise DecodeError(f"invalid Option tag {tag} at offset {self.pos - 1}")

    def seq(self, read, limit):
        n = self.u64()
        # Every element takes at least one byte: a count beyond the bytes left is a lie.
        if n > limit or n > len(self.data) - self.pos:
            raise DecodeError(f"sequence of {n} elements at offset {self.pos} (limit {limit})")
        return [read() for _ in range(n)]

    def variant(self, count):
        v = self.u32()
        if v >= count:
            raise DecodeError(f"enum variant {v} of {count} at offset {self.pos}")
        return v

    def done(self):
        if self.pos != len(self.data):
            raise DecodeError(f"body declares {len(self.data)} bytes but the message ends after {self.pos}")


def envelope(kind, body, limit):
    """The envelope around ``body`` (bytes) of ``kind`` (u16 code)."""
    if len(body) > limit:
        raise ValueError(f"kind 0x{kind:04x} body of {len(body)} bytes exceeds its limit of {limit} bytes")
    return MAGIC + struct.pack("<HHI", PROTOCOL_VERSION, kind, len(body)) + bytes(body)


def peek_header(data, limits):
    """(kind, body) of an envelope after the header checks, in the Rust reader's order: magic,
    version, kind known (``limits`` maps the known codes to their body limits), length limit,
    the whole body present, no trailing bytes."""
    data = bytes(data)
    if len(data) >= 2 and data[:2] != MAGIC:
        raise DecodeError(f"not a navifleet message: magic {data[:2].hex()}, expected 4e46")
    if len(data) >= 4:
        (version,) = struct.unpack("<H", data[2:4])
        if version != PROTOCOL_VERSION:
            raise UnsupportedVersion(version)
    if len(data) < HEADER_LEN:
        raise DecodeError(f"truncated message: need {HEADER_LEN} bytes, have {len(data)}")
    _, kind, length = struct.unpack("<HHI", data[2:10])
    if kind not in limits:
        raise DecodeError(f"unknown message kind 0x{kind:04x}")
    if length > limits[kind]:
        raise DecodeError(f"kind 0x{kind:04x} body of {length} bytes exceeds its limit of {limits[kind]} bytes")
    if len(data) < HEADER_LEN + length:
        raise DecodeError(f"truncated message: need {HEADER_LEN + length} bytes, have {len(data)}")
    if len(data) > HEADER_LEN + length:
        raise DecodeError(f"{len(data) - HEADER_LEN - length} trailing bytes after the body")
    return kind, data[HEADER_LEN:]
