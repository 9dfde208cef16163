# The seed paper's seven-gate track with the powerloop (REFERENCE §3), flown in order 0 → 6 → 0.
# Gates 2 and 3 sit side by side and are both passed toward −y; gate 6 is gate 3's frame passed the other way.
name: powerloop
description: Seven gates with a powerloop (gates 2–3) and a chicane (5 → 6 → 0).
# Three flying laps of a point mass with the same 0.575 N thrust limit and drag, the gate openings as
# constraints, in a minimum-time optimisation: the only hard lower bound known for this track.
point_mass_bound_s: 12.2
reference_laps:
  - {label: "another team, same course (best of 5000 randomised environments; mean 15.68 s, 97.3 % success)",
     three_laps_s: 14.82, source: "docs/MODEL.md"}
gates:
  - {x: 2.0,    y: 3.5,  z: 0.75, yaw: -1.5708}
  - {x: -1.5,   y: 3.5,  z: 2.00, yaw: 0.7854}
  - {x: -0.625, y: 0.0,  z: 0.75, yaw: 1.5708}
  - {x: 0.625,  y: 0.0,  z: 0.75, yaw: 1.5708}
  - {x: -1.5,   y: -3.5, z: 2.00, yaw: 2.356}
  - {x: 2.0,    y: -3.5, z: 0.75, yaw: -1.5708}
  - {x: 0.625,  y: 0.0,  z: 0.75, yaw: -1.5708}
