# The seed paper's reward ablations (section II) and its first progress reward, each against the baseline
# (the paper's final configuration), as `platform report ablations` runs and reports them. A variant is a
# set of config overrides on the base experiment (a reward term is switched on by its scale,
# env.reward.scales.<term>); `claim` is what the paper says of it (sections II and V), which the report
# holds against the measured runs. The first variant is the baseline the others are compared with.
name: ablations
kind: ablations
description: The seed's optional reward terms and its projection progress, each switched on alone against the seed's final reward.
variants:
  - name: baseline
    change: the paper's final reward (table I)
    overrides: {}
  - name: speed bonus
    change: scales.speed = 1.0 (tanh(|v|/3))
    overrides: {env.reward.scales.speed: 1.0}
    claim: the speed bonus encouraged unproductive fast flight
  - name: smoothness
    change: scales.smooth = −0.1 (‖a_t − a_{t−1}‖²)
    overrides: {env.reward.scales.smooth: -0.1}
    claim: the smoothness penalty reduced the aggressive motions needed for the powerloop
  - name: crash penalty
    change: scales.crash = −1.0 per contact after 100 steps
    overrides: {env.reward.scales.crash: -1.0}
    claim: the crash penalty made the policy too conservative near gate edges
  - name: entry half-plane
    change: scales.entry = 20 (one-time, x_g > 0.15 m before gate 3)
    overrides: {env.reward.scales.entry: 20.0}
    claim: mid-loop resets were more effective than the entry bonus
  - name: projection progress
    change: progress along the gate-to-gate segment (Song et al.)
    overrides: {env.reward.progress: projection}
    claim: projection-based progress did not produce successful powerloop traversals
