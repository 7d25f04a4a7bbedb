"""The live nodes: each a step on the node runtime (app/runtime/node.py), within its row of the
graph (app/runtime/graph.py)."""
