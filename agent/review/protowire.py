"""Just enough of the protobuf wire format to read the top-level fields of a Foxglove message
(the image bytes of a `foxglove.CompressedImage`, say) without a protobuf runtime."""

from __future__ import annotations


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    shift = value = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7
        if shift > 63:
            raise ValueError("protobuf: varint too long")


def fields(buf: bytes) -> dict[int, list]:
    """{field number: [values]}: ints for varints and fixed-width fields, bytes for the rest."""
    out: dict[int, list] = {}
    i, n = 0, len(buf)
    while i < n:
        key, i = _varint(buf, i)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, i = _varint(buf, i)
        elif wire == 1:
            value, i = int.from_bytes(buf[i:i + 8], "little"), i + 8
        elif wire == 2:
            size, i = _varint(buf, i)
            value, i = bytes(buf[i:i + size]), i + size
        elif wire == 5:
            value, i = int.from_bytes(buf[i:i + 4], "little"), i + 4
        else:
            raise ValueError(f"protobuf: unsupported wire type {wire}")
        if i > n:
            raise ValueError("protobuf: truncated message")
        out.setdefault(number, []).append(value)
    return out


def compressed_image(buf: bytes) -> tuple[bytes, str]:
    """(data, format) of a `foxglove.CompressedImage` (fields 2 and 3)."""
    f = fields(buf)
    return f.get(2, [b""])[0], f.get(3, [b""])[0].decode(errors="replace")
