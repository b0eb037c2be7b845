"""The synthesis tree's nodes, as the tree figure draws them."""
from __future__ import annotations

from diverse_parts.engine.session import SynthesizedShape
from weights_tools.figures import tree_nodes


def test_tree_nodes_draw_a_leaf_that_stopped_growing_once():
    # 2 iterations x 2 branches where branch 2 completed its plan after one part: its shape is
    # carried into the last level unchanged (as Session.synthesize does) and drawn only once.
    leaves = [SynthesizedShape(["body", "neck-a", "head-a"], (0, 0)),
              SynthesizedShape(["body", "neck-a", "head-b"], (0, 1)),
              SynthesizedShape(["body", "neck-b"], (1,))]
    nodes = tree_nodes(leaves, iterations=2)
    assert [name for _, name in nodes] == ["root", "1", "2", "1-1", "1-2"]
    parts = {name: p for p, name in nodes}
    assert parts["root"] == ["body"] and parts["1"] == ["body", "neck-a"]
    assert parts["2"] == ["body", "neck-b"] and parts["1-2"] == ["body", "neck-a", "head-b"]
