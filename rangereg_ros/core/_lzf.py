"""
LZF (liblzf) decompression and a small compressor, as used by PCD ``binary_compressed``.

The LZF stream is a sequence of chunks, each starting with a control byte ``c``:
``c < 32``: a literal run of ``c + 1`` bytes follows; otherwise a back-reference of length
``(c >> 5) + 2`` (when ``c >> 5 == 7`` the next byte adds to the length) at offset
``((c & 0x1f) << 8) + next_byte + 1`` behind the end of the output so far. A reference may
overlap the bytes it produces (a repeating pattern).
"""

from __future__ import annotations


class LZFError(ValueError):
    """A corrupt or truncated LZF stream."""


def decompress(data: bytes, expected_size: int) -> bytes:
    """Decompress an LZF stream that must expand to exactly ``expected_size`` bytes."""
    src = memoryview(bytes(data))
    n = len(src)
    out = bytearray()
    i = 0
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:
            length = ctrl + 1
            if i + length > n:
                raise LZFError(f'literal run of {length} bytes at input offset {i - 1} '
                               f'runs past the end of the data ({n} bytes)')
            out += src[i:i + length]
            i += length
        else:
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise LZFError('back-reference length byte missing at end of data')
                length += src[i]
                i += 1
            if i >= n:
                raise LZFError('back-reference offset byte missing at end of data')
            offset = ((ctrl & 0x1F) << 8) + src[i] + 1
            i += 1
            length += 2
            start = len(out) - offset
            if start < 0:
                raise LZFError(f'back-reference {offset} bytes behind output position '
                               f'{len(out)} points before the start')
            if offset >= length:
                out += out[start:start + length]
            else:
                pattern = bytes(out[start:])
                reps = -(-length // len(pattern))
                out += (pattern * reps)[:length]
        if len(out) > expected_size:
            raise LZFError(f'data expands past the expected {expected_size} bytes')
    if len(out) != expected_size:
        raise LZFError(f'data expands to {len(out)} bytes, expected {expected_size}')
    return bytes(out)


def compress(data: bytes) -> bytes:
    """Compress with a greedy hash-of-3-bytes LZF encoder (valid for :func:`decompress`)."""
    data = bytes(data)
    n = len(data)
    out = bytearray()
    literal = bytearray()
    table = {}
    i = 0

    def flush():
        for s in range(0, len(literal), 32):
            block = literal[s:s + 32]
            out.append(len(block) - 1)
            out.extend(block)
        literal.clear()

    while i < n:
        ref = None
        if i + 2 < n:
            key = data[i:i + 3]
            cand = table.get(key)
            table[key] = i
            if cand is not None and i - cand - 1 < 8192:
                ref = cand
        if ref is None:
            literal.append(data[i])
            i += 1
            continue
        length = 3
        max_len = min(264, n - i)
        while length < max_len and data[ref + length] == data[i + length]:
            length += 1
        flush()
        offset = i - ref - 1
        code = length - 2
        if code < 7:
            out.append((code << 5) | (offset >> 8))
        else:
            out.append((7 << 5) | (offset >> 8))
            out.append(code - 7)
        out.append(offset & 0xFF)
        i += length
    flush()
    return bytes(out)
