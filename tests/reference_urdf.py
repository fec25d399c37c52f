"""Test helper: the shipped cmap URDFs with their documented defects fixed by hand, for
feeding reference libraries (pytorch-kinematics) independently of ``pipeline.hands.urdf``."""

from __future__ import annotations

from lxml import etree


def original_urdf_fixed(path) -> bytes:
    """The shipped URDF with the documented defects fixed by hand (assets.md §2, fixes 1-3),
    independently of pipeline.hands.urdf: cut after the first ``</robot>``, drop shapes without
    ``<geometry>``, drop the ezgripper's extra ``world`` root and its joint ``fixed``."""
    text = open(path, encoding="utf-8").read()
    end = text.index("</robot>") + len("</robot>")
    root = etree.fromstring(text[:end].encode())
    for tag in ("visual", "collision"):
        for el in root.iter(tag):
            if el.find("geometry") is None:
                el.getparent().remove(el)
    parents = {}
    for j in root.findall("joint"):
        parents.setdefault(j.find("child").get("link"), []).append(j)
    for child, js in parents.items():
        if len(js) > 1:  # two parents: drop the fixed weld from the empty anchor link
            for j in js:
                if j.get("type") == "fixed":
                    anchor = j.find("parent").get("link")
                    root.remove(j)
                    for l in root.findall("link"):
                        if l.get("name") == anchor:
                            root.remove(l)
    return etree.tostring(root)
