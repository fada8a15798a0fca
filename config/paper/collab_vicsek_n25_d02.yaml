# Paper experiment: Figure Col_Vicsek_d02_N25, collaborative (example 2).
# directed Vicsek fractal, N = 25, d = 0.2. Horizon and initial states are ours (the paper gives neither): x_i(0) ~ N(0, I)
# from simulation.seed, observer states 0, rho_i(0) = 0, alpha_i(0) = 1. Horizon 400 s: at
# 100 s rho_i and alpha_i are still adapting (delta not yet reached); see README.
name: collab_vicsek_n25_d02
description: "collaborative (example 2): directed Vicsek fractal, N = 25, d = 0.2"
model:                      # (agent-g-noise-Example2), Section 5.2
  A: [[-1, 1, 0], [0, -2, 1], [0, 0, -3]]
  B: [[1], [1], [1]]
  C: [[1, 0, 1]]
  E: [[1], [0], [1]]
protocol:                   # boxes (protocol2.1)-(protocol2.4)
  kind: collaborative
  d: 0.2
  # The published Q and eta = 1. This Q does not solve (are0) (no Q > 0 does for eta = 1, since
  # A + I/2 is Hurwitz), but it satisfies the Riccati inequality that Lemma lem1col uses, so it
  # is accepted as an explicit override with a warning. Delete Q and eta to use our (are0) design.
  eta: 1
  Q: [[0.4117, 0.1136, 0.0086], [0.1136, 0.2997, 0.0553], [0.0086, 0.0553, 0.1792]]
graph:
  kind: vicsek
  n: 25
  directed: true
disturbance:
  kind: chirp                   # (w_i): w_i = sin(0.1 i t + 0.01 t^2)
simulation:
  t_final: 400.0
  dt: 0.01
  seed: 1
