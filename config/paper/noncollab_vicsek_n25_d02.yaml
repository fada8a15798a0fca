# Paper experiment: Figure NonCol_Vicsek_d02_N25, noncollaborative (example 1).
# directed Vicsek fractal, N = 25, d = 0.2. Horizon and initial states are ours (the paper gives neither): x_i(0) ~ N(0, I)
# from simulation.seed, observer states 0, rho_i(0) = 0.
name: noncollab_vicsek_n25_d02
description: "noncollaborative (example 1): directed Vicsek fractal, N = 25, d = 0.2"
model:                      # (agent-g-noise-Example), Section 5.1
  A: [[0, 1, 1, 0], [-1, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, -2]]
  B: [[0], [1], [0], [1]]
  C: [[1, 0, 0, 0], [0, 1, 0, 0]]
  E: [[0], [1], [0], [1]]
protocol:                   # box (protocol) with the paper's S, T = I and H1
  kind: noncollaborative
  d: 0.2
  S: [[1, 0, 0, 0], [0, 1, 0, -1], [0, 0, 1, 0], [0, 1, 0, 0]]
  T: [[1, 0], [0, 1]]
  H1: [[-1], [0], [-1]]
graph:
  kind: vicsek
  n: 25
  directed: true
disturbance:
  kind: chirp                   # (w_i): w_i = sin(0.1 i t + 0.01 t^2)
simulation:
  t_final: 100.0
  dt: 0.01
  seed: 1
