# torchface-track configuration (torchface/tracking/config.py: TrackConfig). Every key is optional; the
# values below are the defaults. Unknown keys and bad values are errors naming the key.
# Override from the command line with --set SECTION.KEY=VALUE, e.g. --set filter.window=7.
# Units: metres, degrees, frames.
# [lo, hi] after a key: its allowed range ("(" or ")" leaves that end out); outside it: an error.

rigid:
  max_points: 1500          # [50, 200000] model vertices used by ICP (evenly strided over the weighted ones)
  weights:                  # per-region vertex weights: the skull dominates, moving parts count little
    rigid: 1.0              # [0, 100] the rig's `rigid` region (its still upper face)
    face: 0.5               # [0, 100] the rest of the face: cheeks, nose, jaw line
    mouth: 0.05             # [0, 100] the `mouth` region (moves with expression)
    eyes: 0.1               # [0, 100] `eye_left`, `eye_right`
  icp:                      # projective point-to-plane ICP while tracking (from the previous pose)
    max_iterations: 2          # [1, 1000] the joint pose refinement follows: 3 measured no more accurate, 1.6 ms slower
    initial_distance_m: 0.02   # (0, 1] pair distance gate of the first iteration ...
    max_distance_m: 0.008      # (0, 1] ... shrinking by gate_decay per iteration down to this
    gate_decay: 0.4            # (0, 1] (the final gate by the 2nd iteration: convergence is judged there)
    edge_m: 0.02               # (0, 1] depth-edge threshold at 1 m (scaled by depth)
    stencil_px: 2              # [1, 8] neighbour offset for data normals and the edge test
    max_normal_angle_deg: 60.0 # (0, 180] model vs data normal
    max_view_angle_deg: 80.0   # (0, 90] model normal vs ray to the camera (grazing / back-facing)
    huber_m: 0.003             # [0, 1] Huber threshold of the residuals (0 = least squares)
    normals: model             # model | data: whose normals define the point-to-plane distance
    converge_rotation_rad: 0.001   # [0, 1] a step below both ends the iterations
    converge_translation_m: 0.0002 # [0, 1]
    min_inliers: 30            # [6, 1e6]
    damping: 1.0e-06           # [0, 1000]
  init_icp:                 # ICP after a detection (first frame, recovery): wider gate, more steps
    max_iterations: 30
    initial_distance_m: 0.06
    gate_decay: 0.8

filter:                     # temporal filter of the head pose: a constant-velocity fit over the last
                            # `window` poses, weights exp(-j s) j frames back (s: the window's top speed)
  window: 8                 # [1, 60] poses fitted (1 = off; 2 = the newest pose); longer: less jitter, more
                            # error when the head speeds up or slows down
  strength: 1.0             # (0, 1000] > 1 smooths more, < 1 less (divides the speed s)
  translation_scale_m: 0.00875  # (0, 1] per-frame translation that counts as speed 1 (weights fall by e a frame)
  rotation_scale_deg: 3.5   # (0, 180] per-frame rotation that counts as speed 1 (both scales measured for this
                            # fit: the paper's weighted mean had 1 deg and 2.5 mm)

detect:                     # finding the face at the start and after a loss
  method: auto              # auto (the landmark model when installed, then the Haar cascade, then
                            # the head in depth) | landmarks | haar | depth | blob (the nearest
                            # head-sized depth blob: the old depth detector, for comparison)
  haar_scale_factor: 1.1    # (1, 4]
  haar_min_neighbors: 4     # [0, 100]
  min_face_px: 24           # [8, 4096]
  min_depth_m: 0.3          # (0, 20]
  max_depth_m: 2.5          # (0, 20]
  slab_m: 0.15              # (0, 5] depth extent of the nearest blob
  head_min_m: 0.08          # (0, 2] accepted head (blob) width
  head_max_m: 0.35          # (0, 2]
  edge_m: 0.05              # (0, 1] a depth step between two surfaces (up to 1 m; grows with depth)
  start_yaws_deg: [0.0, -25.0, 25.0, -50.0, 50.0]  # [-90, 90] 1 to 16 head yaws (degrees) to start
                            # the ICP from after a detection; the best result is kept

loss:                       # when a frame counts as lost (then the tracker re-detects)
  min_inlier_ratio: 0.3     # [0, 1]
  max_rmse_m: 0.004         # (0, 1]
  max_jump_deg: 15.0        # (0, 180]
  max_jump_m: 0.04          # (0, 10]

expression:                 # the non-rigid stage: blendshape weights by a MAP fit, pose fixed
  fit: true                 # false: keep `weights` fixed (rigid tracking only)
  weights: {}               # [0, 1] shape name -> weight: the fixed expression, or the first start
  texture_reference: rig    # rig (the rig's texture, shaded per frame; a rig without one: previous)
                            # | previous (frame-to-frame model-based optical flow) | first
  joint: true               # refine the head pose jointly with the weights (measured better) or keep it fixed
  solver:
    sigma_geo_m: 0.001      # (0, 1] depth noise scale of the point-to-plane residuals
    sigma_im: 0.05          # (0, 10] intensity noise scale of the photometric residuals (intensity in [0, 1]);
                            # 0.05 beat 0.1 and 0.03 on a validation take (alex_rom_4 at 20 s and 95 s,
                            # prior on alex_rom_3 + jmtechart), not the benchmark's take
    prior_weight: 1.0       # [0, 1e6] multiplies -log p of the animation prior
    use_texture: true
    use_prior: true         # needs --prior; from a track's first frame on (with fewer than the
                            # prior's n previous solutions: its exact marginal over those there are)
    outer_iterations: 2     # [1, 100] re-association / re-linearisation rounds per frame
    inner_iterations: 4     # [1, 100] box-constrained Gauss-Newton iterations per round
    max_distance_m: 0.01    # (0, 1] correspondence gate
    max_normal_angle_deg: 60.0  # (0, 90]
    geometry_normals: auto  # the point-to-plane direction: data (the depth's 3 x 3 stencil normal), model
                            # (the model's at the round's weights: its neutral's plus each shape's change, blended)
                            # or auto: model from a frame's second round on, but data for a track's first fit and
                            # while the adaptation fits the rig to another face (bench/adaptation.py ARKit MAE,
                            # 8 people per rig, ICT / default: exact rigs data 0.031 / 0.036, auto 0.029 / 0.034,
                            # model 0.027 / 0.034; the template adapting data 0.060 / 0.060, auto 0.061 / 0.061,
                            # model 0.067 / 0.059)
    edge_rel: 0.02          # (0, 10] depth discontinuity: a neighbour differs by more than this x depth
    texture_huber: 0.02     # (0, 10] Huber threshold of the photometric residuals
    texture_regions: [mouth, eye_left, eye_right, brow_left, brow_right]  # rig regions; missing ones skipped
    texture_region_gain: 3.0  # [0, 1000] texture weight in texture_regions vs elsewhere
    texture_regions_only: true  # texture rows only there (measured: same accuracy, ~2.5 ms less)
    texture_free_space: true  # rows also where the depth sees through a vertex (an eyelid closed too far)
    texture_footprint_px: 0.65  # [0, 100] the rig's texture is low-passed to a camera pixel (Gaussian std, px)
    max_vertices: 4000      # [1, 1e6] vertices used by the fit (evenly strided)
    init_outer_iterations: 8  # [1, 200] a first frame (start, recovery): more rounds ...
    init_distance_m: 0.04   # (0, 1] ... the correspondence gate shrinking from this to max_distance_m
    init_starts: 3          # [0, 100] extra starts: the shapes that move the face most set to init_start_weight
    init_start_weight: 0.6  # [0, 1]
    joint_pose_sigma_deg: 0.3  # [0, 180] joint refinement: Gaussian prior on the refined pose (0 = none)
    joint_pose_sigma_m: 0.0005 # [0, 1]
  landmarks:                # 2D facial landmarks of the colour image against their places on the rig (the
                            # rig's landmark embedding); used when a frame has landmarks, else the fit runs without
    enabled: true
    sigma_px: 2.0           # (0, 1000] noise scale of a landmark (pixels of the colour image)
    robust: geman_mcclure   # geman_mcclure | huber | none: a landmark's weight falls with its error e,
                            # recomputed every round ((c^2 / (c^2 + e^2))^2, min(1, c / e), 1)
    robust_scale_px: 5.0    # (0, 1000] c
    outlier_px: 25.0        # (0, 10000] a landmark further than this from its projection is left out
    min_presence: 0.5       # [0, 1] the landmarker's face score below which the frame's landmarks go unused
    min_confidence: 0.0     # [0, 1] a landmark below this confidence is left out (else it scales the weight)
    back_facing: false      # also landmarks whose place on the rig faces away from the camera (guessed)
    groups: {contour: 0.0, unstable: 0.25}  # [0, 1] embedding group -> weight (0 = left out; a point's weight
                            # is the product over the listed groups it is in); measured on renders: contour
                            # 3.4-4.2 px off (silhouette points slide), unstable 2.2-2.9 px, lids and lips ~1 px;
                            # `other`: the mesh points in no named group (cheeks, forehead, chin). On validation
                            # wink takes (exact ICT rig) other 0.25 or 0 lowered the mouth error (0.74 -> 0.62-0.64,
                            # 0.59 -> 0.56) but raised the eyes' (0.33 -> 0.33-0.37, 0.21 -> 0.23-0.26) and lost
                            # blink correlation: left at 1
    irises: auto            # auto (when the rig's eyes turn: some shape moves the iris points) | on | off
    offset_px: 10.0         # [0, 1000] the landmarks' shared 2D offset (colour registered to depth only
                            # approximately): std of its Gaussian prior, eliminated per frame (0 = none);
                            # measured: a 3 px misregistration raised the weight MAE 0.072 -> 0.093 without it
adapt:                      # online adaptation of the rig to the person (torchface/adaptation): the identity
                            # in the rig's identity basis, learnt from keyframes while tracking (a rig without
                            # an identity basis is tracked as it is); the result folder gets rig.npz
  enabled: true             # --adapt / --no-adapt
  lag_frames: 1             # [0, 1000] an update due after frame k runs in a worker thread beside the next
                            # frames; its rig is taken up at frame k + lag_frames, waited for if not done
                            # (results do not depend on timing); 0 = in the loop, between frames. 1 gives
                            # the in-the-loop results; measured on the exact rigs (bench/track.py full):
                            # lag 2-3 raised ICT's vertex median 0.50 -> 0.56-0.68 mm
  background: false         # take an update's rig up as soon as it is done, never wait (live sets it)
  min_keyframes: 3          # [1, 1000] keyframes before the first update
  min_new: 1                # [1, 1000] new keyframes since the last update that make one due
  interval: 10              # [1, 100000] frames at least between updates
  settled_mm: 0.1           # [0, 1000] an update moving the fit's vertices less than this (RMS) doubles
  max_interval: 300         # [1, 1e6] the frames to the next update, up to this; a larger move resets it
  significance: 0.001       # (0, 1] the rig is adapted only once the depth shows the face is not the rig's,
                            # at this false-alarm rate per update (the fit's evidence against the chi-square
                            # quantile): an exact rig is left as it is; 1: adapt from the first update; a
                            # calibrated rig (torchface-train rig) is refined from the first update
  keyframes:
    capacity: 12            # [1, 1000] frames kept
    min_novelty: 0.3        # [0, 100] distance to the kept frames a frame needs: |x - x_f| (weights) with
                            # the head rotation between them over view_deg
    view_deg: 20.0          # (0, 180]
    margin_px: 16           # [0, 1000] depth kept around the face's projected box
    refresh: true           # a frame near a kept one tracked with an older rig replaces it
  identity:
    iterations: 3           # [1, 100] Gauss-Newton iterations per update
    sigma_m: 0.002          # (0, 1] depth noise of one row
    row_correlation: 5.0    # [1, 1e6] rows per independent measurement (Kinect noise is correlated over
                            # several pixels): against the identity modes' N(0, 1) prior. Chosen on validation
                            # people (seed 101, alex_rom_4): lower fits the identity closer, and drifts an
                            # exact rig more (surface after 2 s, ICT / default: 30 -> 1.34 / -, 10 -> 1.19 /
                            # 0.94, 3 -> 0.95 / 1.17 mm; exact default rig 0.54 at 30, 0.72 at 3)
    calibrated_row_correlation: 30.0  # [1, 1e6] the same for a rig calibrated to the person (torchface-train
                            # rig): the capture measured its identity, tracking refines it (the demo's user rig,
                            # face vertices in the head frame: 0.47 mm at 30, 0.51 at 15, 0.97 at 5, 0.70 not adapting)
    pose_sigma_deg: 2.0     # (0, 90] prior std of each keyframe's rigid correction
    pose_sigma_m: 0.005     # (0, 1]
    max_distance_m: 0.01    # (0, 1] correspondence gate
    max_vertices: 1500      # [10, 1e6] template vertices used (evenly strided)
    final_rms: false        # re-associate after the last iteration for its RMS (diagnostics)
    max_expression_m: 0.0   # [0, 1] vertices some expression moves farther than this give no rows (0: off)
    expression_uncertainty: 1.0  # [0, 100] a row's variance is sigma^2 + (u d)^2, d the keyframe's expression
                            # displacement there and u this (the template's expressions are the person's only
                            # roughly); 0: every row alike
    skip_regions: [mouth, eye_left, eye_right, brow_left, brow_right]  # no rows there: where expressions
                            # move the face most, a tracked weight's error would be learnt as the shape
                            # (measured on the exact default rig: surface error after 2 s 1.03 mm with all
                            # regions, 0.54 with these left out; 0.50 not adapting)
    landmark_row_correlation: 0.0  # [0, 1e9] with landmarks (expression.landmarks), > 0 adds the keyframes'
                            # landmark rows to the identity fit once the rig adapts, each weighed 1/this. Off: a
                            # landmarker's bias against the rig's embedding is the same in every keyframe and
                            # about the size of the identity's own signal, and it helped some people and hurt
                            # others (surface after 2 s, ICT / default, median (worst) of 8: validation seeds
                            # 2000-2007 at 20 s, off 0.66 (0.89) / 0.74 (1.29) mm, 300 0.68 (0.90) / 0.64 (1.06),
                            # 1000 0.68 / 0.70, 10 0.77 / 2.94; bench/adaptation.py people, off 0.61 (0.81) /
                            # 0.62 (0.68), 300 0.61 (0.81) / 0.68 (0.91))
  correctives:              # smooth per-vertex corrections of the neutral beyond the identity basis
                            # (torchface/adaptation/correctives.py), fitted with it
    count: 0                # [0, 2000] face harmonics (x3 axes); 0: off (on synthetic validation people
                            # inside the identity basis they fit noise: surface error up 0.95 -> 1.08 mm)
    amplitude_m: 0.002      # (0, 1] prior std of the smoothest harmonic's displacement
                            # (the face region: it fades to zero where the face meets the rest of the rig)
  albedo:                   # the person's texture, learnt from the first tracked frames when the rig has none
                            # (the ICT kit ships none): the texture term then aims at it (texture_reference:
                            # rig) instead of the previous frame; rig.npz carries it (torchface/adaptation/albedo.py)
    enabled: false          # learn it when the rig has no texture (needs the rig's UVs); off: measured
                            # (bench/albedo.py, 4 ICT people, landmarks on), the learnt texture tracks slightly
                            # worse than the previous frame's (see bench/albedo.py's docstring); the true one better
    replace: false          # learn it even when the rig has a texture (that texture is not the person's)
    start: 60               # [0, 1e6] the first frame index kept: the first frames are tracked with the
                            # template's identity, further off, and their error would be baked in (measured,
                            # bench/albedo.py, one person: surface 1.67 mm from frame 0, 1.36 from 60)
    refresh: false          # once `frames` are in, a new kept frame replaces the oldest (refitted every `refit`)
    frames: 16              # [1, 1000] tracked frames learnt from; then the texture is final
    every: 3                # [1, 10000] tracked frames between two kept ones
    min_frames: 4           # [1, 1000] frames before the first texture
    refit: 4                # [1, 1000] new frames that make a refit due
    rounds: 3               # [1, 20] shading / albedo alternations
    min_cos: 0.3            # [0, 1] cosine of view and normal under which a vertex gives no sample
    huber: 0.1              # (0, 10] robust scale of the per-vertex combination, relative to the albedo
    max_distance_m: 0.008   # (0, 1] the visibility's depth gate
    texture_px: 256         # [8, 4096] side of the learnt texture
    margin_px: 8            # [0, 1000] colour kept around the face's projected box
