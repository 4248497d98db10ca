"""Campaigns: many runs over a grid or seeded draws of their inputs, on joblib here or on a
Dask cluster (`rhc-hil campaign`), and the latency-injection cases the benches run."""
