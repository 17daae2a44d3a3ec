# Animation prior (torchface-train prior): MPPCA over windows of n+1 frames of blendshape weights.
# Every key is optional; command-line options override these. Unknown keys are an error.
# [lo, hi] after a key: its allowed range ("(" or ")" leaves that end out); outside it: an error.

# Corpus -------------------------------------------------------------------------------------
corpus: []            # take files (.csv Live Link Face, .npz, .json); usually given as --corpus
rig: null             # rig file whose shape names the prior is fitted for; null = ARKit 52
missing: error        # a rig shape the corpus has no data for: error (refuse) | zero (fill 0, reported)
fps: 30.0             # (0, 1000] frame rate of the windows: the tracker's rate (takes are resampled to it)
max_gap_s: 0.5        # (0, 3600] a gap between rows longer than this splits a take; windows never cross it
holdout: auto         # take names (file stems) held out for evaluation; auto = the last take given

# Model --------------------------------------------------------------------------------------
# Chosen by bench/prior.py --grid on the shared takes (fit on two, evaluate on the third, all
# three rotations, pooled held-out log p(x_t | history)): K=1 q=96 n=2 143.7 nats/frame;
# n=3 141.1, n=1 131.1; q=64 116.9; K=2 q=96 137.9; K=4 q=32 and K=8 q=16 far worse (overfit:
# two takes are little data). Revisit K with a bigger corpus.
n: 2                  # [0, 30] frames of history: a window is the current frame and the n before it
K: 1                  # [1, 256] mixture components
q: 96                 # [1, 4096] latent size of each PPCA component (q < (n+1) * m)

# Left and right apart (issue 18: a wink is a wink, in the prior) ---------------------------
# Real takes move both lids together nearly always: fitted on the shared takes alone, the prior's
# current-frame eyeBlink left and right correlate 0.93 given the history (a wink reads as half a
# blink of both eyes, the open lid dragged down with the closed one). The fit also sees copies of
# each training take whose eyeBlink of one side (the right in odd copies, the left in even ones)
# comes from another time of the same take (train/corpus.py with_sides_apart): every channel keeps
# its real motion, the sides decouple (the report's side_correlation: 0.93 -> 0.2-0.4). Chosen on
# validation wink takes, not the benchmark's: alex_rom_4 with winks of seed 2 at 25 s and 95 s,
# exact ICT rig, with landmarks, prior on alex_rom_3 + jmtechart. eyeBlink correlation L/R and
# weight MAE (25 s; 95 s): none 0.35/0.28 0.054; 0.79/0.64 0.043 -> 2 copies, both sides in turn
# 0.94/0.60 0.048; 0.89/0.88 0.041. Measured and not kept: 3 copies all of the right side
# (0.25/0.56 0.054; 0.86/0.89 0.040: the right lid, free of the rest of the face in every copy,
# read noisier in ordinary blinks: bench/track.py's ICT blinkR 0.96 -> 0.93); eyeSquint and eyeWide
# apart too (MAE worse on three of four validation takes of the ICT and default rigs: they are
# barely seen, and their two sides pooled help). Held-out log p(x_t | history) of the real takes
# falls a little (191.1 -> 189.3 nats/frame on the training takes, which are coupled).
sides_apart: [eyeBlink]  # ARKit shape stems (any spelling: eyeBlink_R, EyeBlinkRight, eyeblink)
sides_copies: 2       # [0, 16] decoupled copies of each training take (0 = the corpus as it is)

# EM -----------------------------------------------------------------------------------------
max_iter: 200         # [1, 100000] M-steps at most
tol: 1.0e-5           # (0, 1] stop when the mean log-likelihood changes by less than this (relative)
sigma2_floor_rel: 1.0e-3  # (0, 1] sigma2_k >= this * mean per-dim variance of the training windows
pi_floor: 1.0e-4      # [0, 1) mixing weights >= this (renormalised)
seed: 0               # [0, 4294967295] k-means++ seed; EM is deterministic given it
chunk_size: 4096      # [1, 1e7] windows per E-step chunk (the unit of work on Dask)
dask: null            # null = in-process; local = a LocalCluster here; tcp://HOST:PORT = a scheduler

# Report picture -----------------------------------------------------------------------------
plot_shapes: [jawOpen, eyeBlinkLeft, mouthSmileLeft]

# Search (--search): fit every (K, q, n) below on the training takes, keep the best held-out
# log p(x_t | history) per frame, then fit that one as the prior.
search:
  enabled: false
  K: [1, 2, 4]          # [1, 256]
  q: [32, 64, 96]       # [1, 4096]
  n: [1, 2, 3]          # [0, 30]
