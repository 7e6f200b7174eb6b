"""A Ray cluster of two nodes with one CPU each, for tests/test_sweep.py, started by
`unshare -n sh -c 'ip link set lo up; exec python tests/sweep_cluster.py TMP'` so that Ray binds to loopback
only. Prints the cluster's address, then holds the cluster until its stdin closes.

TMP is Ray's temporary directory (RAY_TMPDIR, where it also notes the running cluster): a fresh one per run,
so a crashed earlier start is never mistaken for this cluster, and a short one, since Ray's socket paths
must stay under 108 characters."""

import os
import sys

os.environ["RAY_TMPDIR"] = sys.argv[1]
os.environ["RAY_USAGE_STATS_ENABLED"] = "0"

from ray.cluster_utils import Cluster  # noqa: E402

cluster = Cluster(initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False})
cluster.add_node(num_cpus=1)
cluster.wait_for_nodes()
print(cluster.address, flush=True)
sys.stdin.read()
cluster.shutdown()
