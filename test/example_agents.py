"""Scenario text shared by the unit and the integration tests (``test/`` is on their path).

``EXAMPLE1_AGENT``: the paper's example-1 agent with its given (S, T, H1) of the
noncollaborative design, as the ``model`` and ``protocol`` sections of a scenario file; put a
``name`` line before it and the ``graph`` (and further) sections after it.
"""

EXAMPLE1_AGENT = """\
model:
  A: [[0, 1, 1, 0], [-1, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, -2]]
  B: [[0], [1], [0], [1]]
  C: [[1, 0, 0, 0], [0, 1, 0, 0]]
  E: [[0], [1], [0], [1]]
protocol:
  kind: noncollaborative
  d: 0.5
  S: [[1, 0, 0, 0], [0, 1, 0, -1], [0, 0, 1, 0], [0, 1, 0, 0]]
  T: [[1, 0], [0, 1]]
  H1: [[-1], [0], [-1]]
"""
