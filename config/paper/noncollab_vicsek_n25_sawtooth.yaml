# Paper experiment: Figure NonCol_Noise_Vicsek_N25, noncollaborative (example 1).
# directed Vicsek fractal, N = 25, disturbance (w_i2). Horizon and initial states are ours (the paper gives neither): x_i(0) ~ N(0, I)
# from simulation.seed, observer states 0, rho_i(0) = 0.
name: noncollab_vicsek_n25_sawtooth
description: "noncollaborative (example 1): directed Vicsek fractal, N = 25, disturbance (w_i2)"
model:                      # (agent-g-noise-Example), Section 5.1
  A: [[0, 1, 1, 0], [-1, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, -2]]
  B: [[0], [1], [0], [1]]
  C: [[1, 0, 0, 0], [0, 1, 0, 0]]
  E: [[0], [1], [0], [1]]
protocol:                   # box (protocol) with the paper's S, T = I and H1
  kind: noncollaborative
  d: 0.5
  S: [[1, 0, 0, 0], [0, 1, 0, -1], [0, 0, 1, 0], [0, 1, 0, 0]]
  T: [[1, 0], [0, 1]]
  H1: [[-1], [0], [-1]]
graph:
  kind: vicsek
  n: 25
  directed: true
disturbance:
  kind: sawtooth                # (w_i2): w_i = i t - round(i t)
simulation:
  t_final: 100.0
  dt: 0.01
  seed: 1
