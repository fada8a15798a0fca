"""Exception types and exit codes shared by the core, the nodes and the command line.

Every user-facing error is one line: what is wrong, where (key path or matrix name), and what
was expected, e.g. ``model.B: expected shape (4, any), found (3, 1)``. ``InputError`` exits 2,
``RunFailed`` exits 1.
"""

# The exit codes of every process (deltasync, agent_node, supervisor_node): a contract.
EXIT_OK = 0  # success
EXIT_FAILED = 1  # the run failed (a valid bag of what happened is left)
EXIT_INPUT = 2  # bad input: usage, a scenario, a violated assumption
EXIT_INTERRUPTED = 130  # SIGINT / SIGTERM

MAX_MESSAGE_CHARS = 400  # an error line is cut here


def one_line(text: str, limit: int = MAX_MESSAGE_CHARS) -> str:
    """A message on one line: control characters escaped, cut at ``limit`` characters."""
    text = str(text)
    if not text.isprintable():
        text = "".join(ch if ch.isprintable() else repr(ch)[1:-1] for ch in text)
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return text


class InputError(ValueError):
    """Bad input: a scenario, a matrix, a parameter or a violated assumption (exit code 2)."""


class ScenarioError(InputError):
    """A scenario file that does not follow the schema."""


class ModelError(InputError):
    """Matrices of an agent model with inconsistent shapes or non-finite entries."""


class GraphError(InputError):
    """A graph specification that cannot be built."""


class DisturbanceError(InputError):
    """A disturbance specification that cannot be built, or a non-finite sample."""


class AssumptionError(InputError):
    """An assumption of the paper that the agent model violates.

    Parameters
    ----------
    assumption : str
        The paper's label, e.g. ``"Assumption 1.5 (minimum-phase)"``.
    detail : str
        Why it fails, e.g. ``"invariant zero at +0.5"``.
    """

    def __init__(self, assumption: str, detail: str):
        self.assumption = assumption
        self.detail = detail
        super().__init__(f"{assumption} fails: {detail}")


class DesignError(InputError):
    """A design override (S, T, H1, eta, epsilon, Q) that lacks its defining property."""


class RunFailed(RuntimeError):
    """A run that failed: divergence, a lost agent, a missing sample (exit code 1)."""


class RunInterrupted(KeyboardInterrupt):
    """A run stopped by SIGINT/SIGTERM at a step boundary; what completed is summarized (exit
    code 130)."""


class DivergenceError(RunFailed):
    """An agent state that became non-finite or exceeded the divergence bound."""

    def __init__(self, agent: int, t: float, detail: str, hint: str):
        self.agent = agent
        self.t = t
        super().__init__(f"agent {agent} diverged at t={t:.6g}: {detail}; {hint}")
