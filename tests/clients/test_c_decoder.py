"""The C client's pose decoder (clients/c/fusiond_client.h) against the codec, and under malformed input.

The harness (clients/c/fuzz_decode.c) is built with AddressSanitizer and UBSan; every datagram sits in a
buffer of exactly its length, so any read past the end, any undefined behaviour, any crash fails the test.
"""

from __future__ import annotations

import shutil
import struct
import subprocess
from pathlib import Path

import msgpack
import numpy as np
import pytest

from fusiond.protocol.codec import decode, encode, encode_pose
from fusiond.protocol.messages import Ack

REPO = Path(__file__).resolve().parents[2]
C_DIR = REPO / "clients" / "c"
CODES = {0, -1, -2, -3, -4, -5, -6, -7, -8, -9, -10}

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")


@pytest.fixture(scope="module")
def harness(tmp_path_factory) -> Path:
    exe = tmp_path_factory.mktemp("c") / "fuzz_decode"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-g", "-O1", "-fsanitize=address,undefined",
                    "-fno-sanitize-recover=all", "-o", str(exe), str(C_DIR / "fuzz_decode.c"), "-lm"], check=True)
    return exe


def run_harness(exe: Path, datagrams: list[bytes]) -> list[str]:
    data = b"".join(struct.pack("<I", len(d)) + d for d in datagrams)
    out = subprocess.run([str(exe)], input=data, capture_output=True, timeout=120)
    assert out.returncode == 0, out.stderr.decode()[-2000:]
    assert b"runtime error" not in out.stderr and b"AddressSanitizer" not in out.stderr, out.stderr.decode()[-2000:]
    return out.stdout.decode().splitlines()


def random_poses(rng, n: int) -> list[bytes]:
    out = []
    for i in range(n):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        sig = rng.random() < 0.7
        out.append(encode_pose(int(rng.integers(0, 256)), int(rng.integers(0, 2**32)), int(rng.integers(0, 2**63)),
                               int(rng.integers(0, 2**32)), rng.uniform(-900, 900, 3), q, rng.uniform(-180, 180, 3),
                               int(rng.integers(0, 4)), int(rng.integers(-10**6, 10**6)),
                               float(rng.random()) if sig else None, float(rng.random()) if sig else None,
                               int(rng.integers(2, 9)) if rng.random() < 0.1 else None))
    return out


def test_c_decoder_reads_every_pose_the_codec_writes(harness):
    rng = np.random.default_rng(11)
    poses = random_poses(rng, 300)
    # unknown keys of every kind are skipped (the protocol's extension rule)
    extra = msgpack.unpackb(poses[0], raw=False)
    extra.update({"zz": {"a": [1, 2.5, None, {"b": b"\x00" * 40}]}, "x": True, "s": "text" * 20, "e": 2**64 - 1})
    poses.append(msgpack.packb(extra, use_bin_type=True))
    lines = run_harness(harness, poses)
    got = [ln for ln in lines if ln.startswith("pose")]
    assert len(got) == len(poses)
    for line, data in zip(got, poses):
        want = decode(data)
        f = line.split()
        assert f[1] == "0", (line, want)
        assert int(f[2]) == want.dev and int(f[3]) == want.imu_seq
        assert np.allclose([float(x) for x in f[4:7]], want.p, atol=1e-6)
        assert (f[7] == "nan") == (want.p_sigma is None)


def test_c_decoder_reads_the_ack_and_its_cookie_and_rejects_it_as_a_pose(harness):
    lines = run_harness(harness, [encode(Ack(0, None, 3, ck=bytes(range(16)))), encode(Ack(5))])
    assert lines == ["pose -6", "ack 0 0 16", "pose -6", "ack 0 5 0"]


def _mutations(rng, seeds: list[bytes], n: int) -> list[bytes]:
    out = []
    for i in range(n):
        d = bytearray(seeds[int(rng.integers(len(seeds)))])
        kind = i % 6
        if kind == 0:  # flip bytes
            for _ in range(int(rng.integers(1, 6))):
                d[int(rng.integers(len(d)))] = int(rng.integers(256))
        elif kind == 1:  # truncate
            d = d[: int(rng.integers(0, len(d)))]
        elif kind == 2:  # insert random bytes
            k = int(rng.integers(len(d)))
            d[k:k] = rng.integers(0, 256, int(rng.integers(1, 12)), dtype=np.uint8).tobytes()
        elif kind == 3:  # pure noise
            d = bytearray(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes())
        elif kind == 4:  # huge lengths / deep nesting headers
            d = bytearray(rng.choice([b"\xdf\xff\xff\xff\xff", b"\xdd\xff\xff\xff\xff", b"\xdb\xff\xff\xff\xff",
                                      b"\xc6\xff\xff\xff\xff", b"\x91" * 40, b"\x81\xa1z" * 30, b"\xc9\xff\xff\xff\xff\x01"]))
            d = bytes(seeds[0][:1]) + bytes(d) if rng.random() < 0.5 else bytes(d)
            d = bytearray(d)
        else:  # a valid map with a key's value swapped for another type
            m = msgpack.unpackb(seeds[int(rng.integers(len(seeds)))], raw=False)
            key = list(m)[int(rng.integers(len(m)))]
            m[key] = [None, "x", 1.5, [1, 2], {"a": 1}, float("nan"), -1, 2**64 - 1, b"b"][int(rng.integers(9))]
            d = bytearray(msgpack.packb(m, use_bin_type=True))
        out.append(bytes(d))
    return out


def test_c_decoder_survives_malformed_datagrams_with_an_error_code(harness):
    rng = np.random.default_rng(5)
    seeds = random_poses(rng, 20) + [encode(Ack(0, None, 3, ck=b"k" * 16))]
    bad = _mutations(rng, seeds, 6000)
    lines = run_harness(harness, bad)
    pose_codes = [int(ln.split()[1]) for ln in lines if ln.startswith("pose")]
    ack_codes = [int(ln.split()[1]) for ln in lines if ln.startswith("ack")]
    assert len(pose_codes) == len(bad) == len(ack_codes)  # one answer per datagram: no crash, no hang
    assert set(pose_codes) <= CODES and set(ack_codes) <= CODES
    assert sum(c < 0 for c in pose_codes) > 0.8 * len(bad)
    # what is not one complete MessagePack map (truncated, trailing bytes, reserved tags) the C decoder
    # rejects too; it does not check that strings are UTF-8 (keys are compared as bytes), the codec does
    for data, code in zip(bad, pose_codes):
        try:
            whole = msgpack.unpackb(data, raw=True, strict_map_key=False)
        except Exception:
            whole = None
        if not isinstance(whole, dict):
            assert code != 0, f"C accepted {data!r}, not one MessagePack map"
