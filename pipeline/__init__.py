"""SLOP: chatter stability lobes of machine tools with nonlinear joints.

Notebook use::

    import pipeline
    slop = pipeline.load("slop", feed=0.04)                       # the default experiment
    other = pipeline.load("slop", feed=0.04, **{"cutting.ks": 2000})
    pipeline.experiments()                                        # every experiment, as a DataFrame
    pipeline.stack("slop", along="cutting.ks", feed=0.04).b_crit  # b_crit over cutting.ks
    pipeline.load("study", name="preload").b_crit.sel(preload=140)  # a study (stage=study study=preload)
"""
__version__ = "0.2.0"


def load(dataset, /, feed=None, root=None, incomplete=False, **params):
    """Open one dataset (``linearization``, ``lobes``, ``impact``, or per feed
    ``slop``, ``timedomain``, ``comparison``, ``robust``; ``study`` with
    ``name=...``) of the experiment with ``params`` ({dotted configuration key:
    value}; the defaults for the rest). The store root: ``root``, else
    ``$SLOP_STORE``, else the project's ``data/``. A sweep or study that was
    interrupted is refused, unless ``incomplete=True``: then what is not done
    is NaN."""
    from .experiment_store import load as _load

    return _load(dataset, feed=feed, root=root, incomplete=incomplete, **params)


def experiments(root=None):
    """Every experiment and feed of the store (pandas DataFrame)."""
    from .experiment_store import table

    return table(root)


def stack(name, along, feed=None, root=None, **params):
    """One dataset of every experiment that differs in ``along``, stacked along it."""
    from .experiment_store import stack as _stack

    return _stack(name, along, feed=feed, root=root, **params)


def open_remote(url):
    """Open a store copied to object storage (``s3://``, ``gs://``, ...: any fsspec
    URL) read-only, after checking it is whole."""
    from .store import open_url

    return open_url(url)
