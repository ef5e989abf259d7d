"""The README's Python examples run as they are written, on 1 and 2 ranks.

A user copies them first, so they are tested like the demos: each example is run in
order in one namespace (the later ones use the earlier ones' ``comm``, ``cloud`` and
``h``), with the runs shortened to their first steps and nothing else changed.
"""

import re
import sys
from pathlib import Path

import numpy as np

from pfem_dolfinx import Kind

README = Path(__file__).resolve().parents[1] / "README.md"


def _examples() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def _shortened(example: str, old: str, new: str) -> str:
    assert old in example, f"the README example no longer has {old!r}"
    return example.replace(old, new)


def test_the_readme_examples_run_as_written(shared_tmp, monkeypatch):
    examples = _examples()
    assert len(examples) == 4, "a README example was added or removed: test it here"
    monkeypatch.chdir(shared_tmp)   # the examples write output/ and run.npz where they run
    # Example 1 installs interrupt.abort_on_uncaught_exception's hook: pytest's own
    # process gets its hook back afterwards.
    monkeypatch.setattr(sys, "excepthook", sys.excepthook)
    namespace: dict = {}

    # 1. A run with an extractor, output and checkpoints: 0.4 s shortened to 0.01 s.
    run = _shortened(examples[0], "sim.run(0.4,", "sim.run(0.01,")
    exec(compile(run, f"{README}, example 1", "exec"), namespace)
    history = namespace["sim"].history
    assert len(history) >= 2 and history[-1]["t"] > 0.0099
    # The extractor sees the water's front, not the far wall (at x = 0.58 m).
    assert 0.146 <= history[-1]["front"] < 0.16
    comm = namespace["comm"]
    if comm.rank == 0:
        assert (shared_tmp / "run.npz").exists()
        assert any((shared_tmp / "output" / "run").glob("*.csv"))
    comm.barrier()

    # 2. The alpha shape, the dolfinx mesh and the particle <-> dof maps of the cloud.
    exec(compile(examples[1], f"{README}, example 2", "exec"), namespace)
    fem, cloud, p = namespace["fem"], namespace["cloud"], namespace["p"]
    fem.to_function(cloud.x[:, 0].copy(), p)    # the maps it shows, both ways
    back = np.zeros(cloud.n)
    fem.from_function(p, back)
    assert np.array_equal(back[fem.particles], cloud.x[fem.particles, 0])

    # 3. The first run continued, with closing output that a stop signal lets finish:
    # to 0.02 s instead of 0.5.
    steps = namespace["sim"].step_count
    more = _shortened(examples[2], "sim.run(0.5,", "sim.run(0.02,")
    exec(compile(more, f"{README}, example 3", "exec"), namespace)
    assert namespace["sim"].step_count > steps and namespace["sim"].t > 0.0199

    # 4. Two fluids, one step.
    exec(compile(examples[3] + "\nsim.run(0.002)\n", f"{README}, example 4", "exec"),
         namespace)
    two_fluids = namespace["sim"]
    assert len(two_fluids.history) >= 1
    assert set(np.unique(two_fluids.cloud.material[two_fluids.cloud.kind == Kind.FLUID])) == {0, 1}


def _anchor(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_every_link_between_the_documents_finds_its_file_and_heading():
    root = README.parent
    documents = [README, root / "docs" / "measured.md", root / "validation" / "README.md"]
    broken = []
    for document in documents:
        text = re.sub(r"```.*?```", "", document.read_text(), flags=re.S)
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            linked = (document.parent / path).resolve() if path else document
            if not linked.exists():
                broken.append(f"{document.name}: {target} (no such file)")
            elif anchor and linked.suffix == ".md":
                headings = re.findall(r"^#+ (.*)$", linked.read_text(), flags=re.M)
                if anchor not in {_anchor(h) for h in headings}:
                    broken.append(f"{document.name}: {target} (no such heading)")
    assert not broken, "\n".join(broken)
