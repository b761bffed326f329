"""Rendering streams: a song twice as long needs no more memory, on one chain and on
parallel streams. Two measures: how many of the frames already handed out are still alive
(a weak reference to each; the caller drops it), which must not grow with the song, and the
process's resident memory read after every frame (Linux's /proc/self/statm) on one chain:
each frame is 192 KiB, so a renderer that held them would grow by the extra frames'."""

from __future__ import annotations

import gc
import os
import weakref

import pytest
import torch

FRAME_BYTES = 256 * 256 * 3
STATM = "/proc/self/statm"


def _resident() -> int:
    with open(STATM) as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _growth(renderer, n: int, streams: int) -> int:
    """Most the resident memory rose above its level before rendering ``n`` frames."""
    from renderer_fixtures import dance

    poses = dance(n, 256, seed=1)
    start = _resident()
    highest, count = start, 0
    for _ in renderer.render(poses, streams=streams, chunk=10):
        highest = max(highest, _resident())
        count += 1
    assert count == n
    return highest - start


def _most_alive(renderer, n: int, streams: int) -> int:
    """Most frames handed out earlier and still alive while a song of ``n`` frames renders."""
    from renderer_fixtures import dance

    handed_out, most = [], 0
    for frame in renderer.render(dance(n, 256, seed=1), streams=streams, chunk=10):
        handed_out.append(weakref.ref(frame))
        del frame
        gc.collect(0)
        most = max(most, sum(ref() is not None for ref in handed_out))
    return most


@pytest.mark.parametrize("streams", [1, 2])
def test_frames_handed_out_are_not_kept(streams):
    from renderer.render import Renderer

    renderer = Renderer.from_pretrained("fast", device="cpu")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        short, long = _most_alive(renderer, 20, streams), _most_alive(renderer, 40, streams)
    finally:
        torch.set_num_threads(before)
    # The same small bound for either length: not growing with the song. (Not long <= short: with
    # two streams which of the last frames a worker still holds is down to thread timing, so 1 of
    # 20 then 2 of 40 happens on a loaded machine; a renderer that held frames keeps 20 and 40.)
    assert max(short, long) <= 2, f"{streams} stream(s): {short} of 20 and {long} of 40 frames kept alive"


def _glibc_mallopt():
    """glibc's mallopt, or None on another C library."""
    import ctypes

    try:
        return ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return None


M_MMAP_THRESHOLD = -3  # glibc's malloc.h
DEFAULT_MMAP_THRESHOLD = 128 * 1024


@pytest.mark.skipif(not os.path.exists(STATM), reason="reads resident memory from Linux's /proc")
def test_twice_the_song_needs_no_more_memory(streams=1):
    from renderer.render import Renderer

    renderer = Renderer.from_pretrained("fast", device="cpu")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    # glibc raises its mmap threshold after big blocks are freed, and then keeps freed frames in
    # the heap, where the resident size says nothing about what is alive (40 frames "rose" 18
    # to 40 frames above 20 on a loaded machine, a clean renderer). A fixed threshold below a
    # frame maps each frame on its own and unmaps it when it is freed: resident = alive.
    mallopt = _glibc_mallopt()
    if mallopt is not None:
        mallopt(M_MMAP_THRESHOLD, 64 * 1024)
    try:
        _growth(renderer, 20, streams)  # warm-up: tuning, caches, the allocator's pools
        short, long = _growth(renderer, 20, streams), _growth(renderer, 40, streams)
    finally:
        torch.set_num_threads(before)
        if mallopt is not None:
            mallopt(M_MMAP_THRESHOLD, DEFAULT_MMAP_THRESHOLD)
    assert long - short < 8 * FRAME_BYTES, (
        f"{streams} stream(s): 40 frames rose {(long - short) / FRAME_BYTES:.1f} frames' memory above 20 frames"
    )
