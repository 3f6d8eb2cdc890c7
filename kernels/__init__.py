"""Accelerator kernels (e.g. Pallas) with the same signatures as the pure-JAX paths they replace.

Each kernel is selected through the backend switch of the stage it accelerates; the pure-JAX path
is always the reference it is tested against.
"""
