"""Bridges to other libraries: ``interop.pyro`` turns a declared DBN into a Pyro model (``msp.to_pyro``)."""
