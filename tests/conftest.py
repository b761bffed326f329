"""Fixtures shared by the test files."""

import numpy as np
import pytest
import torch


def write_drum_song(path, seconds: float, sample_rate: int, swell: bool = False):
    """A kick drum on every half second (120 BPM) over a 110 Hz bass line (``swell``: whose
    loudness rises and falls every 2 s); written as a WAV file at ``path``."""
    import soundfile as sf

    t = np.arange(int(seconds * sample_rate)) / sample_rate
    y = 0.2 * np.sin(2 * np.pi * 110 * t)
    if swell:
        y *= 0.6 + 0.4 * np.sin(2 * np.pi * 0.5 * t)
    for b in np.arange(0, seconds, 0.5):
        i = int(b * sample_rate)
        n = min(2000, len(y) - i)
        y[i : i + n] += 0.8 * np.sin(2 * np.pi * 60 * t[:n]) * np.exp(-t[:n] * 40)
    sf.write(path, y.astype(np.float32), sample_rate)
    return path


def crop_by_hand(image: np.ndarray, box, out_size: int) -> np.ndarray:
    """(out_size, out_size, C) float64: the square ``box`` (x0, y0, x1, y1, continuous pixel
    coordinates: pixel i covers [i, i + 1)) of ``image`` resampled bilinearly, edges repeated.
    An independent reference for renderer.detect.backends.crop_square (cv2.warpAffine with a
    pre-shrink), so checks of code that crops do not get their expected value from it: output
    pixel j's centre j + 0.5 lies at x0 + (j + 0.5) / scale in the image, i.e. at pixel index
    x0 + (j + 0.5) / scale - 0.5. Meant for boxes at most ~1.5x the output (no area filter)."""
    x0, y0, x1, _ = (float(v) for v in box)
    scale = out_size / (x1 - x0)
    centres = (np.arange(out_size) + 0.5) / scale - 0.5
    img = np.asarray(image, np.float64)

    def taps(coords, n):
        lo = np.floor(coords)
        w = coords - lo
        lo = lo.astype(int)
        return np.clip(lo, 0, n - 1), np.clip(lo + 1, 0, n - 1), w

    ya, yb, wy = taps(y0 + centres, img.shape[0])
    xa, xb, wx = taps(x0 + centres, img.shape[1])
    rows = img[ya] * (1 - wy)[:, None, None] + img[yb] * wy[:, None, None]
    return rows[:, xa] * (1 - wx)[None, :, None] + rows[:, xb] * wx[None, :, None]


@pytest.fixture
def one_thread():
    """Tiny models run fastest on one thread, above all on a shared 2-core machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


class ImportFailed(pytest.Item):
    """Stands for the tests of a module that failed to import: it fails, the run goes on."""

    def __init__(self, *, error: BaseException, **kwargs):
        super().__init__(**kwargs)
        self.error = error

    def runtest(self):
        raise self.error

    def repr_failure(self, excinfo, style=None):
        return f"{self.path.name} failed to import, so none of its tests ran:\n{self.error}"

    def reportinfo(self):
        return self.path, None, f"{self.path.name}::import"


class GuardedModule(pytest.Module):
    """A test module whose import error (a fault at import time, a missing dependency) fails
    its own tests instead of aborting the whole run as a collection error."""

    def collect(self):
        try:
            return super().collect()
        except Exception as err:  # pytest.skip's exception is a BaseException: skips still skip
            return [ImportFailed.from_parent(self, name="import", error=err)]


def pytest_pycollect_makemodule(module_path, parent):
    if module_path.name.startswith("test_"):
        return GuardedModule.from_parent(parent, path=module_path)
    return None


def interruptible() -> None:
    """``preexec_fn`` for a child that a test sends Ctrl-C: SIGINT as a terminal delivers it. A
    test run started in the background (nohup, a CI runner) ignores SIGINT, and a child would
    inherit that and never see the signal."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)
