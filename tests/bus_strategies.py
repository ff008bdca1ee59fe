"""Hypothesis strategies for the CAN message table, shared by the codec and DBC tests."""
from __future__ import annotations

from hypothesis import strategies as st

from bus.messages import MessageDef, Signal


def value_strategy(sig: Signal) -> st.SearchStrategy:
    """Valid physical values of one signal (None too where "not available" exists)."""
    if sig.is_integer:
        values = st.integers(*sig.raw_limits)
    else:
        values = st.floats(sig.minimum, sig.maximum, allow_nan=False, allow_infinity=False)
    return st.one_of(values, st.none()) if sig.invalid_raw else values


def values_strategy(message: MessageDef) -> st.SearchStrategy:
    """Valid values of every signal of a message."""
    return st.fixed_dictionaries({s.name: value_strategy(s) for s in message.signals})
