"""Protocol synthesis for both of the paper's protocols, from a scenario's model and overrides."""

from deltasync_ros.design.collaborative import CollaborativeDesign, synthesize_collaborative
from deltasync_ros.design.noncollaborative import (
    NoncollaborativeDesign,
    synthesize_noncollaborative,
)


def synthesize(model, protocol):
    """Synthesize the protocol described by a ``ProtocolSpec`` for ``model``.

    Raises ``AssumptionError`` or ``DesignError`` (both exit code 2 on the command line).
    """
    if protocol.kind == "noncollaborative":
        return synthesize_noncollaborative(
            model, d=protocol.d, delta=protocol.delta, S=protocol.S, T=protocol.T, H1=protocol.H1
        )
    return synthesize_collaborative(
        model,
        d=protocol.d,
        delta=protocol.delta,
        eta=protocol.eta,
        epsilon=protocol.epsilon,
        Q=protocol.Q,
        rho0=protocol.rho0,
        alpha0=protocol.alpha0,
        precompensator=protocol.precompensator,
    )


__all__ = [
    "CollaborativeDesign",
    "NoncollaborativeDesign",
    "synthesize",
    "synthesize_collaborative",
    "synthesize_noncollaborative",
]
