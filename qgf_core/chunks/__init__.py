"""The HDF5 chunk store: frames stored once, chunk examples pointing at them (see docs/architecture.md)."""
