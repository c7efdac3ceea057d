"""Simulated lamp hardware: the firmware image on libsimavr (see hil_sim/README.md)."""
