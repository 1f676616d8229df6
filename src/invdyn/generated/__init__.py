"""Numpy modules written by ``python -m invdyn.codegen``; do not edit by hand."""
