"""Feed workers as processes joined by zenoh (issue 13; docs/DEPLOY.md, "Cluster").

- :mod:`~service.cluster.ownership`: which live worker owns a feed (rendezvous hashing);
- :mod:`~service.cluster.keys`: the cluster's key expressions;
- :mod:`~service.cluster.registry`: feed definitions served to the workers;
- :mod:`~service.cluster.statestore`: the feeds' registration states (failover);
- :mod:`~service.cluster.worker`: the ``stillpoint worker`` process.
"""
