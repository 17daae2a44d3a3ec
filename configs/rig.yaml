# Calibration (torchface-train rig): the user's own rig from a capture and a template rig.
# Every key is optional; command-line options override these. Unknown keys are an error.
# [lo, hi] after a key: its allowed range ("(" or ")" leaves that end out); outside it: an error.

protocol: null          # capture protocol (null = configs/capture.yaml)
reaggregate: true       # fuse the capture again against the template at the fitted identity
texture: true           # bake the neutral scan's colours into the rig's UV texture
texture_size: 512       # [16, 8192] texels per side of the baked texture
landmarks: true         # write USER_RIG.landmarks.npz (where MediaPipe's landmarks sit on the rig) when the landmarks extra is installed
min_expressions: 8      # [0, 1000] expression scans (besides the neutral) a capture must give, else an error naming the missing ones
picture_shapes: [jawOpen, mouthSmileLeft, eyeBlinkLeft]   # shown template vs user in the report picture

identity:               # morphable-model fit to the neutral scan (point-to-plane)
  iterations: 30        # [1, 1000]
  sigma_m: 0.002        # (0, 1] scan noise the data term is scaled by
  reg: 1.0              # [0, 1e6] weight of |c|^2 (1 = the modes' N(0, 1) prior)
  rigid: true           # refine the scan-from-model rigid transform too
  translation_sigma_m: 0.003  # [0, 1] prior on its translation (scale and depth offset are nearly confounded)
  max_distance_m: 0.02  # (0, 1] pair rejection distance, first iteration ...
  max_distance_final_m: 0.004   # (0, 1] ... shrinking to this
  max_normal_deg: 60.0  # (0, 180]
  region_weight: 0.2    # [0, 100] data weight in mouth and eyes

nonrigid:               # per-expression rigid correction, weight fit, non-rigid ICP
  mode: normal          # normal: offsets along the vertex normals (no tangential drift) | free: 3-D
  stiffness: [30.0, 10.0, 3.0]  # (0, 1e6] Laplacian smoothness per level (coarse to fine)
  iterations: 3         # [1, 100] correspondence updates per level
  point_to_point: 0.1   # [0, 1] share of point-to-point in the data term
  max_distance_m: 0.008 # (0, 1]
  max_normal_deg: 60.0  # (0, 180]
  prior: 1.0            # [0, 1e6] pull towards the blendshape fit (outside mouth/eyes); measured on
                        # rendered captures: lower values fit the scans' bias (worse vertices)
  region_data_weight: 0.2   # [0, 100] depth weight in mouth/eyes (unreliable there)
  region_prior_gain: 20.0   # [0, 1e6] blendshape-prior multiplier in mouth/eyes
  sigma_m: 0.001        # (0, 1] weight fit: scan noise
  weight_sigma: 0.3     # (0, 100] weight fit: std of the prior around the protocol's generic weights
  weight_iterations: 3  # [1, 100]
  rigid_iterations: 5   # [0, 1000] ICP on the rigid region per scan (0 = off)
  cg_rtol: 1.0e-6       # (0, 1)
  cg_max_iter: 400      # [1, 100000]

ebfr:                   # example-based facial rigging
  beta: 1.0             # [0, 1e6] transferred template Laplacian coordinates
  gamma: 0.001          # [0, 1e6] anchor to the template deltas (unobserved shapes)
  mu: 1.0e-5            # [0, 1e6] weight re-estimation: pull to the generic weights (m^2)
  alternations: 4       # [1, 100] blendshape solve / weight re-estimation rounds
  reestimate_neutral: false
  eig_tol: 1.0e-9       # (0, 1)
  cg_min_shift: 0.05    # [0, 1e6]
