# dask.distributed cluster of the time-domain sweep
n_workers: 2     # local worker processes (one thread each)
address: null    # tcp://HOST:PORT of an existing scheduler to use instead
connect_timeout: 5.0   # s to reach `address` before giving up with an error
