"""CAN bus description: the declarative message table (`bus.messages`), codecs generated from it
(`bus.codec`), DBC generation (`bus.dbc`, writes `bus/aac.dbc`) and bus-load budgets (`bus.load`).
Imports only python-can, cantools and the standard library."""
