"""Protocol synthesis for both of the paper's protocols, from a scenario's model and overrides."""

import dataclasses
import math
import warnings

import numpy as np

from deltasync_ros.design.collaborative import CollaborativeDesign, synthesize_collaborative
from deltasync_ros.design.noncollaborative import (
    NoncollaborativeDesign,
    synthesize_noncollaborative,
)
from deltasync_ros.errors import DesignError, InputError
from deltasync_ros.inputs import one_line


def _synthesize(model, protocol):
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


def synthesize(model, protocol):
    """Synthesize the protocol described by a ``ProtocolSpec`` for ``model``.

    Numeric faults are bad input, not crashes: an overflow, an invalid operation or a division
    by zero inside the synthesis (numpy raises them here), and a LAPACK failure, become one
    ``DesignError`` line. Other numeric warnings (scipy's ill-conditioning) become design
    warnings. A d or delta that comes out zero or non-finite is refused like ``d: 0``.

    Raises ``AssumptionError`` or ``DesignError`` (both exit code 2 on the command line).
    """
    with warnings.catch_warnings(record=True) as caught, \
            np.errstate(over="raise", invalid="raise", divide="raise"):
        warnings.simplefilter("always")
        try:
            design = _synthesize(model, protocol)
        except (FloatingPointError, np.linalg.LinAlgError, ArithmeticError) as exc:
            raise DesignError(
                f"protocol: the {protocol.kind} synthesis fails numerically for this model and "
                f"these parameters ({type(exc).__name__}: {one_line(exc, 120)})"
            ) from None
        except InputError:  # our own refusals (an assumption, an override) stay as they are
            raise
        except ValueError as exc:  # scipy refuses matrices that became non-finite
            if "inf" not in str(exc) and "NaN" not in str(exc):
                raise
            raise DesignError(
                f"protocol: the {protocol.kind} synthesis fails numerically for this model and "
                f"these parameters ({one_line(exc, 120)})"
            ) from None
    key = "d" if protocol.d is not None else "delta"
    for name in ("d", "delta"):
        value = getattr(design, name)
        if not (math.isfinite(value) and value > 0):
            raise DesignError(
                f"protocol.{key}: gives {name} = {value:g}; expected {name} finite and > 0 "
                f"(choose a larger or smaller protocol.{key})"
            )
    extra = tuple(dict.fromkeys(one_line(f"{type(w.message).__name__}: {w.message}", 200)
                                for w in caught))
    if extra:
        design = dataclasses.replace(design, warnings=tuple(design.warnings) + extra)
    return design


__all__ = [
    "CollaborativeDesign",
    "NoncollaborativeDesign",
    "synthesize",
    "synthesize_collaborative",
    "synthesize_noncollaborative",
]
