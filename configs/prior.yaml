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
