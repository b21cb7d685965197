"""The compiled wire walkers (womd_io.wire_jit): fields as the Python walk finds them, output
sizes retried when the first guess is short, malformed fields refused, and scenes whose
sub-messages outgrow the guesses decoded by the fast path exactly as upb does."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from womd_helpers import assert_scenarios_equal, f32, f64, ld, point, varint, vint
from womd_io import codec, wire, wire_jit
from womd_io.codec import decode_scenario, decode_scenario_generic


def _random_messages(seed: int, count: int) -> list[bytes]:
    rng = np.random.default_rng(seed)
    msgs = []
    for _ in range(count):
        body = b""
        for _ in range(int(rng.integers(0, 12))):
            f = int(rng.choice([1, 7, 15, 16, 300, 2**20]))  # one- to four-byte keys
            kind = int(rng.integers(0, 4))
            if kind == 0:
                body += vint(f, int(rng.choice([0, 5, 200, 2**33, -1])))
            elif kind == 1:
                body += f64(f, float(rng.normal()))
            elif kind == 2:
                body += f32(f, float(rng.normal()))
            else:
                size = int(rng.choice([0, 3, 130, 20_000]))  # one- to three-byte lengths
                body += ld(f, bytes(rng.integers(0, 256, size, np.uint8)))
        msgs.append(body)
    return msgs


def _spans(msgs: list[bytes]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    raw = b"".join(ld(1, m) for m in msgs)
    top = wire.message_fields(raw, 0, len(raw))
    starts = np.array([a for _f, _w, a, _z in top], np.int64)
    ends = np.array([z for _f, _w, _a, z in top], np.int64)
    return np.frombuffer(raw, np.uint8), starts, ends


def test_message_tokens_equal_the_python_walk() -> None:
    """Every wire type, multi-byte keys, varints and lengths: the compiled walker finds the
    fields (number, wire type, value bytes, varint value) the Python walk finds."""
    buf, starts, ends = _spans(_random_messages(7, 80))
    raw = buf.tobytes()
    tok = wire_jit.message_tokens(buf, starts, ends)
    # message_fields gives (number, wire type, value start, value end), and for a varint
    # (number, wire type, value end, value)
    expected = [
        (m, f, w, v0, v1)
        for m, (a, z) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True))
        for f, w, v0, v1 in wire.message_fields(raw, a, z)
    ]
    cols = (tok.msg, tok.fnum, tok.wt, tok.start, tok.end, tok.value)
    got = [
        (m, f, w, z, v) if w == wire.WT_VARINT else (m, f, w, a, z)
        for m, f, w, a, z, v in zip(*(c.tolist() for c in cols), strict=True)
    ]
    assert got == expected and len(got) > 200


def test_token_output_is_retried_when_the_guess_is_short() -> None:
    """2,000 two-byte fields in one message: more than the first guess (total / 64 + 256)."""
    body = b"".join(vint(1, i % 100) for i in range(2000))
    buf, starts, ends = _spans([body])
    assert wire_jit.capacities(len(body) // 2 + 1, len(body) // 64 + 256)[0] < 2000
    tok = wire_jit.message_tokens(buf, starts, ends)
    assert tok.value.tolist() == [i % 100 for i in range(2000)]
    assert np.array_equal(tok.end - tok.start, np.ones(2000, np.int64))


@pytest.mark.parametrize(
    "body",
    [
        vint(1, 1) + b"\x08" + b"\xff" * 10 + b"\x01",  # varint longer than 10 bytes
        b"\x08" + b"\xff" * 9 + b"\x02",  # 10th byte with bits beyond 64
        ld(2, b"abcd")[:-1],  # length running past the message
        f64(3, 1.0)[:-2],  # fixed64 running past the message
        b"\x0b\x0c",  # group wire types
        b"\x00\x01",  # field number 0
    ],
)
def test_malformed_fields_fall_back(body: bytes) -> None:
    raw = ld(1, body)
    buf = np.frombuffer(raw, np.uint8)
    start = len(raw) - len(body)
    with pytest.raises(wire.Fallback):
        wire_jit.message_tokens(buf, np.array([start]), np.array([len(raw)]))


def test_scene_with_more_points_and_lane_states_than_guessed() -> None:
    """A lane of 6,000 empty MapPoints, a stop sign of 5,000 packed one-byte lane ids and a
    step of 1,500 empty lane states outgrow the first output sizes (bytes / 16 + 256): the
    walkers retry and the scene is still decoded by the fast path, equal to upb's."""
    lane = b"".join(ld(8, b"") for _ in range(6000)) + ld(8, point(1.0, 2.0, 3.0))
    stop = ld(1, b"".join(varint(i % 128) for i in range(5000))) + ld(2, point(0.0, 1.0))
    states = b"".join(ld(1, b"") for _ in range(1500)) + ld(1, vint(1, 9) + vint(2, 4))
    payload = (
        ld(5, b"big") + f64(1, 0.0) + ld(8, vint(1, 5) + ld(3, lane))
        + ld(8, vint(1, 6) + ld(7, stop)) + ld(7, states)
    )  # fmt: skip
    scn, cols = codec._fast_decode(payload)  # raises Fallback if a walker gave up
    assert cols.points.shape == (6002, 3) and cols.points[-2].tolist() == [1.0, 2.0, 3.0]
    assert cols.controlled_lanes.tolist() == [i % 128 for i in range(5000)]
    assert scn.signal_states.lane_id.shape == (1501,)
    assert scn.signal_states.lane_id[-1] == 9 and scn.signal_states.state[-1] == 4
    assert_scenarios_equal(decode_scenario(payload), decode_scenario_generic(payload))


def test_tracks_interleaved_and_unknown_layouts() -> None:
    """Ids after the states and varint-encoded ``valid`` of several bytes are read by the
    track walker; an unknown field in a state sends the scene to upb, with equal results."""
    state = f64(2, 1.5) + f32(5, 4.0) + b"\x58" + varint(1 << 40)  # valid: a 6-byte varint
    fast_track = ld(3, state) + ld(3, f64(4, 2.0)) + vint(2, 3) + vint(1, (1 << 64) - 7)
    payload = ld(5, b"t") + f64(1, 0.0) + f64(1, 0.1) + ld(2, fast_track)
    scn, _ = codec._fast_decode(payload)
    assert scn.tracks.object_id.tolist() == [-7] and scn.tracks.object_type.tolist() == [3]
    assert scn.tracks.valid.tolist() == [[True, False]]
    assert_scenarios_equal(decode_scenario(payload), decode_scenario_generic(payload))
    odd_track = fast_track.replace(ld(3, state), ld(3, state + vint(12, 1)))
    odd = payload.replace(ld(2, fast_track), ld(2, odd_track))
    with pytest.raises(wire.Fallback):
        codec._fast_decode(odd)
    assert_scenarios_equal(decode_scenario(odd), decode_scenario_generic(odd))


def test_kernels_compile_where_no_cache_folder_is_writable(womd_sample_path: Path) -> None:
    """With no writable cache location numba refuses ``cache=True``; the walkers are then
    compiled in the process and decode the real scene as before."""
    code = (
        "import numba.core.caching as c\n"
        "c.CacheImpl._locator_classes = []\n"  # what numba sees when nothing is writable
        "from womd_io import iter_records, wire_jit\n"
        "from womd_io.codec import _fast_decode\n"
        "assert type(wire_jit.track_states._cache).__name__ == 'NullCache'\n"
        "(rec,) = iter_records(sys.argv[1])\n"
        "scn, cols = _fast_decode(rec.payload)\n"
        "print(scn.tracks.valid.shape, cols.points.shape)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", "import sys\n" + code, str(womd_sample_path)],
        capture_output=True, text=True, timeout=300, check=True,
    )  # fmt: skip
    assert out.stdout.strip() == "(83, 91) (19636, 3)"
