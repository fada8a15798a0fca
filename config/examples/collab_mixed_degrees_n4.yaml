# Theorem 2a: a collaborative agent that is not uniform rank. Two channels: y1 = x1 has relative
# degree 1 (x1' = -x1 + 0.5 x2 + u1) and y2 = x2 relative degree 2 (x2' = x3, x3' = 0.3 x1 - x2
# - x3 + 0.5 x4 + u2); x4' = -2 x4 + x1 is stable zero dynamics (invariant zero at -2). The
# infinite-zero orders are 1 and 2, so Theorem 2 alone does not apply: `design` builds the
# precompensator (orders 3, 3 after it) and the protocol runs on the augmented agent.
name: collab_mixed_degrees_n4
model:
  A: [[-1.0, 0.5, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.3, -1.0, -1.0, 0.5], [1.0, 0.0, 0.0, -2.0]]
  B: [[1.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0]]
  C: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]
  E: [[0.0], [0.0], [1.0], [0.5]]
protocol:
  kind: collaborative
  d: 0.25
  precompensator: auto
graph:
  kind: edges
  n: 4
  edges: [[1, 2], [2, 3], [1, 3], [3, 4]]
  directed: true
disturbance:
  kind: chirp
simulation:
  t_final: 30.0
  dt: 0.005
  seed: 1
