# Figure-eight track of the same course simulator (REFERENCE §3); gates 1 and 4 are the same frame.
name: lemniscate
description: Figure eight through a shared centre gate.
gates:
  - {x: 1.5,  y: 3.5,  z: 0.75, yaw: -1.57}
  - {x: 0.0,  y: 5.25, z: 1.50, yaw: 0.0}
  - {x: -2.0, y: 7.0,  z: 0.75, yaw: -1.57}
  - {x: 1.5,  y: 7.0,  z: 0.75, yaw: 1.57}
  - {x: 0.0,  y: 5.25, z: 1.50, yaw: 0.0}
  - {x: -2.0, y: 3.5,  z: 0.75, yaw: 1.57}
