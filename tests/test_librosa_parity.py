"""The run-time features (plain numpy, nothing compiled at start-up) give librosa's numbers.

librosa 0.11 is the reference: the same mel/MFCC, multirate CQT chroma, YIN pitch, RMS,
onset strength and beat tracker, called with the contract's hop on the same frame grid.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

librosa = pytest.importorskip("librosa")

from generator.music import music_features  # noqa: E402
from train.data.synthetic.music import make_song  # noqa: E402

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "features.py"


@pytest.fixture(scope="module")
def both():
    spec = importlib.util.spec_from_file_location("features_benchmark", BENCH)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    m = make_song(seed=3, seconds=20.0).music()
    return music_features(m), bench.librosa_features(m)


def test_spectral_columns_match_librosa(both):
    ours, ref = both
    assert ours.shape == ref.shape
    np.testing.assert_allclose(ours[:, 0:20], ref[:, 0:20], atol=0.02)  # MFCC (values ~1-300)
    np.testing.assert_allclose(ours[:, 20:32], ref[:, 20:32], atol=1e-4)  # chroma CQT
    np.testing.assert_allclose(ours[:, 32], ref[:, 32], atol=1e-4)  # pitch
    np.testing.assert_allclose(ours[:, 33], ref[:, 33], rtol=1e-3, atol=1e-6)  # RMS
    np.testing.assert_allclose(ours[:, 34], ref[:, 34], rtol=1e-3, atol=1e-3)  # onset strength


def test_beats_match_librosa(both):
    ours, ref = both
    a, b = np.flatnonzero(ours[:, 35]), np.flatnonzero(ref[:, 35])
    assert len(a) > 20
    assert abs(len(a) - len(b)) <= 1
    same = np.mean([np.min(np.abs(b - f)) <= 1 for f in a])
    assert same >= 0.95
