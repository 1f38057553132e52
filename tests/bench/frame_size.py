"""Bytes per grain of a levee trajectory's particle frames, each frame compressed alone at
zstd 3 as the writer's chunks do, and with the alternative roundings considered for them.

    python3 tests/bench/frame_size.py RUN/trajectory.mcap [MIN_TIME_S]

Needs the PyPI `mcap`, `mcap-protobuf-support`, `zstandard` and `numpy` packages. A partial
file (`trajectory.mcap.partial`) must be passed through `levee recover` first. Frames before
MIN_TIME_S (prototype s) are skipped: a run started from an earlier run's checkpoint copies
that run's frames.
"""
import math
import sys

import numpy as np
import zstandard
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

path = sys.argv[1]
t_min = float(sys.argv[2]) if len(sys.argv) > 2 else 0.0
frames = []
with open(path, "rb") as f:
    r = make_reader(f, decoder_factories=[DecoderFactory()])
    for _, _, msg, dec in r.iter_decoded_messages(topics=["/particles"]):
        if msg.log_time / 1e9 >= t_min:
            frames.append(np.frombuffer(dec.data, dtype="<f4").reshape(-1, 5).astype(np.float64))
if not frames:
    sys.exit("no particle frames")
print(f"{len(frames)} frames of {len(frames[0])} points")


def report(name, enc):
    cz = zstandard.ZstdCompressor(level=3)
    total = sum(len(cz.compress(enc(a))) for a in frames)
    print(f"{name:45s} {total / sum(len(a) for a in frames):6.2f} B/point")


def rounded(a, q, bits=10):
    b = a.copy()
    b[:, :4] = np.round(b[:, :4] / q) * q
    out = b.astype("<f4")
    mask = np.uint32((0xFFFFFFFF << (23 - bits)) & 0xFFFFFFFF)
    out[:, 4] = (out[:, 4].view("<u4") & mask).view("<f4")
    return out.tobytes()


r_min = frames[0][:, 3].min()
q = 2.0 ** math.floor(math.log2(r_min / 50))
report("as stored", lambda a: a.astype("<f4").tobytes())
report(f"1/50 of the smallest radius ({r_min / 50:.3e} m)", lambda a: rounded(a, r_min / 50))
report(f"power of two ({q:.3e} m)", lambda a: rounded(a, q))
report("power of two, speed to 7 bits", lambda a: rounded(a, q, 7))
report("twice the power of two", lambda a: rounded(a, 2 * q))
