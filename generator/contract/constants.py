"""Audio/motion alignment: one video frame is exactly one feature hop (as in EDGE)."""

FPS = 30
HOP_LENGTH = 735
SAMPLE_RATE = FPS * HOP_LENGTH  # 22050 Hz
N_FEATURES = 36
# Column layout of the (T, 36) music features.
MFCC = slice(0, 20)
CHROMA = slice(20, 32)
PITCH = 32
RMS = 33
ONSET = 34
BEAT = 35
MIN_SECONDS = 1.0
MAX_SECONDS = 3600.0  # longest song read (1 h: ~320 MB of samples at SAMPLE_RATE)
MIN_SOURCE_RATE, MAX_SOURCE_RATE = 1000, 768000  # sample rates a file may declare (Hz)
