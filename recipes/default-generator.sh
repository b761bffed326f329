#!/usr/bin/env bash
# The shipped generator (generator/weights/default.safetensors), rebuilt from the project's own
# commands. Needs the development data (DATA: the ballroom motion capture in dance_with_music/
# and real_motion/) and Debian's game-music packages (apt-get download). On a 2-core AMD EPYC
# (AVX2) the data set takes ~6 min, stage 1 ~25 min, stage 2 ~20 min, stage 3 ~7 min (the other core busy).
set -euo pipefail
DATA=${DATA:-../shared/data}
OUT=${OUT:-runs/default-generator}
# The file it was fine-tuned from (architecture, music encoder, pose VAE): the earlier default,
# kept in git history; not yet a recipe of its own.
START=${START:-$OUT/start.safetensors}
[ -f "$START" ] || { mkdir -p "$OUT"; git show ee6db4d:generator/weights/default.safetensors > "$START"; }

# 1. The set: 74 recorded songs (train/real_music.json), each danced twice per style by the
#    motion-graph teacher over the real clips (held-out ballroom sequences never enter), plus
#    every training ballroom sequence with its own music.
dance2video-train corpus --out "$OUT/data" --motion-root "$DATA" --seeds 2

# 2. Stage 1: the new styles, a move vocabulary fitted anew to the real dances.
dance2video-train generator --data "$OUT/data/set" -o "$OUT/stage1" --init "$START" --refit-moves \
    --steps 2400 --critics-judge target --seed 2 --threads 2

# 3. Stage 2: styles pushed apart (contrastive and critic terms up) and poses spread wider.
dance2video-train generator --data "$OUT/data/set" -o "$OUT/stage2" --init "$OUT/stage1/generator.safetensors" \
    --steps 1000 --lambda-style 3 --lambda-style-cls 3 --lambda-spread 8 --critics-judge target --seed 3 --threads 2

# 4. Stage 3: wider still (~7 min on one thread).
dance2video-train generator --data "$OUT/data/set" -o "$OUT/stage3" --init "$OUT/stage2/generator.safetensors" \
    --steps 600 --lambda-style 3 --lambda-style-cls 3 --lambda-spread 16 --critics-judge target --seed 5 \
    --threads 1 --export "$OUT/default.safetensors"

# 5. Judge it beside real dancers before shipping (copy it over generator/weights/ if it is better).
python benchmarks/real_motion.py --data "$DATA" --weights "$OUT/default.safetensors"
