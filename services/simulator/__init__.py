"""Device simulator: Imocap-GIS units doing the paper's Table 4 protocol (`kinestream simulate`).

`services.simulator.core` is the pure API (`simulate_session`, `SimSession`) that other services
may import in their tests.
"""
