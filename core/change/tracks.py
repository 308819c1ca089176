"""Track ids over any number of surveys: a track is a connected component of the links between
consecutive surveys (TagLab's genet, NOAA's colony), numbered in order of first appearance."""
from __future__ import annotations


def assign_tracks(colony_ids: list[list[int]], links: list[list[tuple[int, int]]]) -> list[dict[int, int]]:
    """colony_ids[s]: the colony ids of survey s; links[s]: (id in survey s, id in survey s + 1) pairs.
    Returns one {colony id: track id} per survey."""
    if len(links) != max(len(colony_ids) - 1, 0):
        raise ValueError(f"{len(links)} link lists for {len(colony_ids)} surveys")
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def find(x):
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for s, ids in enumerate(colony_ids):
        for c in ids:
            find((s, int(c)))
    for s, pairs in enumerate(links):
        for a, b in pairs:
            ra, rb = find((s, int(a))), find((s + 1, int(b)))
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)  # the root stays the earliest node
    number: dict[tuple[int, int], int] = {}
    out = []
    for s, ids in enumerate(colony_ids):
        m = {}
        for c in sorted(int(x) for x in ids):
            root = find((s, c))
            if root not in number:
                number[root] = len(number)
            m[c] = number[root]
        out.append(m)
    return out
