#!/usr/bin/python3
"""Writes the hand-made seed inputs of the fuzz targets into corpus/<target>/.

Each seed is a well-formed input that reaches deep into its target (a frame
that decodes, weights that decode, a stream that records an episode), in
the byte layout of fuzz_input.h: Byte is one byte; Int(lo, hi) four bytes,
big-endian v, giving lo + v % (hi - lo + 1); Bool a byte's low bit; Float
four big-endian bytes of the IEEE bits; Bytes(max) an Int(0, max) length,
then that many bytes. What libFuzzer finds is kept beside these.

Run with Debian's Python (PIL comes with python3-matplotlib):
    /usr/bin/python3 tests/fuzz/make_seeds.py
"""
import io
import os
import struct

from PIL import Image

HERE = os.path.dirname(os.path.abspath(__file__))


def byte(v):
    return bytes([v & 0xFF])


def int_(value, lo, hi):
    return struct.pack(">I", value - lo)  # value - lo < hi - lo + 1


def bool_(b):
    return byte(1 if b else 0)


def float_(f):
    return struct.pack(">f", f)


def bytes_(data, max_size):
    return int_(len(data), 0, max_size) + data


def write(target, name, data):
    folder = os.path.join(HERE, "corpus", target)
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, name), "wb") as f:
        f.write(data)


def image_seeds():
    img = Image.new("RGB", (5, 4), (10, 200, 30))
    for enc, fmt, name in ((1, "PNG", "png-5x4"), (2, "JPEG", "jpeg-5x4")):
        out = io.BytesIO()
        img.save(out, format=fmt)
        write("image_fuzz", name, byte(enc) + bool_(False) + out.getvalue())
    # Raw RGB8 with its declared size.
    write("image_fuzz", "raw-2x2", byte(3) + bool_(True) + int_(2, -2, 300) + int_(2, -2, 300) + bytes(range(12)))


def weights_seeds():
    data = int_(1, -1, 5)  # WEIGHT_SHARING_PER_SAMPLE
    data += bytes_(struct.pack("<q", 7), 512)
    data += bytes_(struct.pack("<f", 0.25), 256)
    data += bytes_(struct.pack("<qq", 7, 8), 512)
    data += bytes_(struct.pack("<ff", 0.25, 0.25), 256)
    data += struct.pack("<ff", 0.5, 0.5)
    write("weights_blob_fuzz", "two-rows", data)


def world_model_seeds():
    write("world_model_fuzz", "small-unchanged", byte(1) + int_(0, 0, 8))
    # A tensor cut short: a refusal naming it.
    write("world_model_fuzz", "small-tensor-cut", byte(1) + int_(1, 0, 8) + int_(0, -3, 70) + byte(12) +
          int_(0, 0, 1000) + int_(1, 0, 3) + float_(0.5))


def record_seeds():
    def start(episode, task=0):
        return (byte(0) + byte(episode) + byte(task) + int_(0, -1, 2) + byte(1) + int_(0, -1, 2) + bool_(False))

    def step(episode, index, action):
        return (byte(1) + byte(episode) + int_(index, -2, 40) + int_(index, -1, 1000) + byte(1) + byte(1) +
                int_(2, 0, 5) + bool_(False) + bool_(False) + bool_(True) + int_(action, -1, 6) + bool_(False) +
                bool_(False))

    def end(episode, count):
        return byte(4) + byte(episode) + int_(count, -1, 40)

    def override(episode, index, kind, reason):
        return byte(3) + byte(episode) + int_(index, -1, 40) + byte(kind) + bytes_(reason, 300)

    seed = start(0) + step(0, 0, 1) + step(0, 1, 2) + override(0, 2, 1, b"on_grass") + step(0, 2, 3) + end(0, 3)
    write("record_session_fuzz", "one-episode", seed)
    write("record_session_fuzz", "two-episodes-interleaved",
          start(1) + start(2, 1) + step(1, 0, 4) + step(2, 0, 2) + step(1, 1, 0) + end(2, 1) + byte(5) + byte(1))


image_seeds()
weights_seeds()
world_model_seeds()
record_seeds()
