# dask.distributed cluster of the sweeps
n_workers: 2     # local workers: one per core
processes: false # false: threads of this process (the kernels release the GIL; nothing to start);
                 # true: worker processes (a worker that dies is replaced and its task rerun)
address: null    # tcp://HOST:PORT of an existing scheduler to use instead
connect_timeout: 5.0   # s to reach `address` before giving up with an error
