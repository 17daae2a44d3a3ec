# The calibration capture protocol (torchface/calibration/protocol.py: Protocol). `torchface-track capture`
# shows each expression's instruction, counts down `countdown_s`, then records `hold_s` seconds
# labelled with the expression's `name` while the person holds it and slowly turns the head as
# `head_turn` says. `weights` are the expression's generic ARKit weights (names from ARKit's 52;
# a shape not listed is 0): calibration starts from them and re-estimates them per person.
# Unknown keys, unknown ARKit names, weights outside [0, 1] and a first expression that is not
# `neutral` are errors naming the key. Units: seconds, degrees.
# [lo, hi] after a key: its allowed range ("(" or ")" leaves that end out); outside it: an error.

countdown_s: 3.0          # [0, 60] countdown before each expression; its frames are recorded unlabelled
head_turn:
  instruction: >-
    While holding the expression, slowly turn your head to the left and to the right (about 25
    degrees each way) and a little up and down, keeping your eyes on the screen.
  yaw_deg: 25.0           # [0, 60] the turn asked for, each side
  pitch_deg: 10.0         # [0, 45]
  period_s: 4.0           # (0, 120] one left-right-left sweep

expressions:
  - name: neutral
    instruction: Relax your face completely, mouth closed, eyes open, looking ahead.
    weights: {}             # [0, 1] each weight
    hold_s: 6.0             # (0, 600] seconds
  - name: jaw_open
    instruction: Open your mouth as wide as you can.
    weights: {jawOpen: 1.0}
    hold_s: 4.0
  - name: jaw_half
    instruction: Open your mouth halfway, relaxed, as if saying "ah" softly.
    weights: {jawOpen: 0.5}
    hold_s: 3.0
  - name: smile
    instruction: Smile broadly with your lips closed.
    weights: {mouthSmileLeft: 1.0, mouthSmileRight: 1.0, cheekSquintLeft: 0.4, cheekSquintRight: 0.4}
    hold_s: 4.0
  - name: smile_open
    instruction: Smile broadly showing your teeth.
    weights: {mouthSmileLeft: 1.0, mouthSmileRight: 1.0, jawOpen: 0.3, mouthUpperUpLeft: 0.4, mouthUpperUpRight: 0.4}
    hold_s: 4.0
  - name: smile_left
    instruction: Smile with the left side of your mouth only (your own left).
    weights: {mouthSmileLeft: 1.0}
    hold_s: 3.0
  - name: smile_right
    instruction: Smile with the right side of your mouth only (your own right).
    weights: {mouthSmileRight: 1.0}
    hold_s: 3.0
  - name: frown
    instruction: Pull the corners of your mouth down, a sad frown.
    weights: {mouthFrownLeft: 1.0, mouthFrownRight: 1.0}
    hold_s: 3.0
  - name: pucker
    instruction: Pucker your lips as for a kiss.
    weights: {mouthPucker: 1.0}
    hold_s: 3.0
  - name: funnel
    instruction: Round your lips into a funnel, as when saying "oo" in "shoe".
    weights: {mouthFunnel: 1.0, jawOpen: 0.2}
    hold_s: 3.0
  - name: mouth_left
    instruction: Push your closed mouth to your left.
    weights: {mouthLeft: 1.0}
    hold_s: 3.0
  - name: mouth_right
    instruction: Push your closed mouth to your right.
    weights: {mouthRight: 1.0}
    hold_s: 3.0
  - name: lip_roll
    instruction: Roll both lips inward over your teeth.
    weights: {mouthRollLower: 1.0, mouthRollUpper: 1.0}
    hold_s: 3.0
  - name: stretch
    instruction: Stretch your lips wide sideways, teeth together, as in a grimace.
    weights: {mouthStretchLeft: 1.0, mouthStretchRight: 1.0}
    hold_s: 3.0
  - name: cheek_puff
    instruction: Puff out both cheeks with air, lips closed.
    weights: {cheekPuff: 1.0}
    hold_s: 3.0
  - name: sneer
    instruction: Wrinkle your nose and raise your upper lip, a sneer.
    weights: {noseSneerLeft: 1.0, noseSneerRight: 1.0, mouthUpperUpLeft: 0.3, mouthUpperUpRight: 0.3}
    hold_s: 3.0
  - name: brows_up
    instruction: Raise your eyebrows as high as you can, surprised.
    weights: {browInnerUp: 1.0, browOuterUpLeft: 1.0, browOuterUpRight: 1.0}
    hold_s: 3.0
  - name: brows_down
    instruction: Lower and pull your eyebrows together, an angry frown.
    weights: {browDownLeft: 1.0, browDownRight: 1.0}
    hold_s: 3.0
  - name: eyes_closed
    instruction: Close both eyes gently, face otherwise relaxed.
    weights: {eyeBlinkLeft: 1.0, eyeBlinkRight: 1.0}
    hold_s: 3.0
  - name: blink_left
    instruction: Close your left eye only (your own left).
    weights: {eyeBlinkLeft: 1.0}
    hold_s: 3.0
  - name: blink_right
    instruction: Close your right eye only (your own right).
    weights: {eyeBlinkRight: 1.0}
    hold_s: 3.0
  - name: jaw_left
    instruction: Open your mouth slightly and slide your jaw to your left.
    weights: {jawLeft: 1.0, jawOpen: 0.2}
    hold_s: 3.0
  - name: jaw_right
    instruction: Open your mouth slightly and slide your jaw to your right.
    weights: {jawRight: 1.0, jawOpen: 0.2}
    hold_s: 3.0
