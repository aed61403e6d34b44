"""A recorded response from a bag: the commanded ``voltage`` and the measured ``position``
per sample, via the analysis's bag reader; :class:`IdentificationError` if the bag lacks them."""

from __future__ import annotations

import numpy as np

from piezo_control.identification.fit import IdentificationError


def load_response(path: str, namespace: str | None = None) -> tuple:
    """``(t, v, x)`` of a bag with the loop's position and voltage topics."""
    from piezo_control.analysis.analyze import AnalysisError, load_bag
    try:
        data = load_bag(path, namespace)
    except AnalysisError as exc:
        raise IdentificationError(f"{path}: {exc} (identification needs the 'position' and "
                                  "'voltage' topics)") from None
    except Exception as exc:  # noqa: BLE001 - an unreadable bag is bad input, said plainly
        raise IdentificationError(f"{path}: cannot read the bag ({exc}); identification needs "
                                  "the 'position' and 'voltage' topics") from None
    if data.voltage is None or data.x_measured is None:
        raise IdentificationError(f"{path}: no 'voltage' or no measured 'position' per sample")
    return (np.asarray(data.t, float), np.asarray(data.voltage, float),
            np.asarray(data.x_measured, float))


__all__ = ["load_response"]
