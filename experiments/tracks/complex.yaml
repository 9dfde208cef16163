# Six-gate track of the same course simulator (REFERENCE §3).
name: complex
description: Six gates with two stacked gates at (−2.0, −3.5).
gates:
  - {x: 1.5,  y: 3.5,  z: 0.75, yaw: -0.7854}
  - {x: -1.5, y: 3.5,  z: 0.75, yaw: 0.7854}
  - {x: -2.0, y: -3.5, z: 2.00, yaw: 1.5708}
  - {x: -2.0, y: -3.5, z: 0.75, yaw: -1.5708}
  - {x: 1.0,  y: -1.0, z: 2.00, yaw: 3.1415}
  - {x: 1.0,  y: -3.5, z: 0.75, yaw: 0.0}
