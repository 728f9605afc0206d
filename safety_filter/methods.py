"""The one registry of collision-probability methods: :data:`METHODS`.

Every method has a probability function in :mod:`safety_filter.probability`
(``(pairs, **options) -> (B,)``, dispatched by :func:`~safety_filter.probability.evaluate`);
the methods the MPC can enforce also have a constraint form in
:mod:`safety_filter.constraints` (``(pairs, eps) -> (quadratic, linear, offset)``, dispatched
by :func:`~safety_filter.constraints.constraint_coefficients`). The tables those modules
publish are views of this one: ``probability.METHODS`` (every name), ``VALID_UPPER_BOUND`` and
``constraints.CONSTRAINT_METHODS``.

The registry names the functions rather than holding them: both modules read it when they are
imported, so it imports neither. Adding a method is one row here plus its function(s).
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Method:
    """One method of :data:`METHODS`.

    Attributes:
        probability: name of its function in :mod:`safety_filter.probability`.
        constraint_form: name of its MPC form in :mod:`safety_filter.constraints`, or ``None``
            if the filter cannot enforce it.
        valid_bound: whether it is guaranteed ``>= exact`` for every input (estimates and
            geometric margins are not bounds).
    """

    probability: str
    constraint_form: str | None
    valid_bound: bool


METHODS: dict[str, Method] = {
    "exact": Method("_exact", None, True),
    "monte_carlo": Method("_monte_carlo", None, False),
    "lambert2008": Method("_lambert2008", None, False),
    "bounding_volume": Method("_bounding_volume", "_bounding_volume_form", False),
    "park2018": Method("_park2018", None, True),
    "zhu2019": Method("_zhu2019", "_zhu_form", True),
    "hardy2013": Method("_hardy2013", None, True),
    "thomas2021": Method("_thomas2021", "_thomas_form", False),
    "ncx2_bound": Method("_ncx2_bound", "_ncx2_form", True),
    "halfspace_bound": Method("_halfspace_bound", "_halfspace_form", True),
    "pcc_bound": Method("_pcc_bound", "_pcc_form", True),
}

#: The methods with a constraint form, in registry order.
CONSTRAINT_METHODS: tuple[str, ...] = tuple(
    name for name, method in METHODS.items() if method.constraint_form is not None)


def functions(namespace: dict[str, object], field: str) -> dict[str, object]:
    """``{name: namespace[getattr(method, field)]}`` for every method that has ``field``: a
    module's dispatch table from its ``globals()`` (a misspelt name fails at import)."""
    return {name: namespace[getattr(method, field)] for name, method in METHODS.items()
            if getattr(method, field) is not None}
