"""SLOP: chatter stability lobes of machine tools with nonlinear joints.

Notebook use::

    import pipeline
    slop = pipeline.load("slop", feed=0.04)          # xarray.Dataset
    slop.stable.plot()
"""
__version__ = "0.1.0"


def load(name, feed=None, root="data"):
    """Open a dataset of the store by name (and feed): see ``pipeline.store.load``."""
    from .store import load as _load

    return _load(name, feed=feed, root=root)
