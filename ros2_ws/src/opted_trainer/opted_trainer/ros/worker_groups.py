"""Worker groups' names, one home for them: a group is a simulator, a camera student and an MPC
controller in their own namespace (`/group0`, ...; '' for the single group in the root
namespace), feeding the one trainer (docs/graph.md, "Several rollout worker groups")."""
from __future__ import annotations

import re
from typing import Sequence

GROUP_NAME = re.compile(r'[A-Za-z][A-Za-z0-9_]*')


def group_names(count: int) -> tuple[str, ...]:
    """`opted graph --groups N`: one group in the root namespace, or group0 .. group<N-1>."""
    return ('',) if count == 1 else tuple(f'group{i}' for i in range(count))


def group_topic(group: str, topic: str) -> str:
    """Worker group `group`'s `topic` below a node's ~/input or ~/output (the group '': `topic`)."""
    return f'{group}/{topic}' if group else topic


def check_groups(groups: Sequence[str]) -> tuple[str, ...]:
    """The worker groups' namespaces: [''] (one group, the root namespace) or distinct names."""
    groups = tuple(groups)
    if groups == ('',):
        return groups
    bad = [g for g in groups if not GROUP_NAME.fullmatch(g)]
    if not groups or bad or len(set(groups)) != len(groups):
        raise ValueError(f"groups: {list(groups)}; expected [''] or distinct names like "
                         "'group0' (a letter, then letters, digits, _)")
    return groups


def in_group(group: str, name: str) -> str:
    """The absolute name of `name` inside worker group `group` ('': the root namespace)."""
    return f'/{group}/{name}' if group else f'/{name}'


def group_clock(group: str) -> list[tuple[str, str]]:
    """A named group's nodes keep to its own sim time: /clock is `/<group>/clock` for them."""
    return [('/clock', 'clock')] if group else []
