"""YAML for settings: the safe loader, with a key given twice in one mapping an error rather than
the last one silently winning (used by ``pr_model`` and ``slam_pr`` config files alike). Merge keys
(``<<: *anchor``) work as in ``yaml.safe_load``: a key given beside a merge overrides the merged one."""

from __future__ import annotations

from typing import Any

import yaml


class _UniqueKeyLoader(yaml.SafeLoader):
    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(None, None, f"key {key!r} is given twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def load(text: str) -> Any:
    """Parse ``text`` like ``yaml.safe_load``; raises ``yaml.YAMLError`` (also for a repeated key)."""
    return yaml.load(text, Loader=_UniqueKeyLoader)
