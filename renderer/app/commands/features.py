"""Extract the (T, 36) music features of a song, one row per video frame.

Writes an .npz with `features` (T, 36) float32, `fps`, `beats` (s) and the source path.
Columns: 0-19 MFCC, 20-31 chroma CQT, 32 pitch, 33 RMS, 34 onset strength, 35 beat flag.
"""

from __future__ import annotations

from generator.music import load_music, music_features, save_features, track_beats


def add_arguments(p):
    p.add_argument("music", help="audio file (wav, flac, ogg, mp3, m4a, or a video with sound)")
    p.add_argument("-o", "--output", required=True, help="output .npz")


def run(args):
    from renderer.app.commands import common

    common.check_output(args.output, (".npz",), inputs=(args.music,))
    music = load_music(args.music)
    feats = music_features(music)
    save_features(args.output, feats, music)
    tempo, beats = track_beats(feats[:, 34])
    print(f"{args.output}: {len(feats)} frames, {music.duration:.1f} s, tempo {tempo:.1f} BPM, {len(beats)} beats")
