"""Execute notebooks in place with nbclient on this interpreter (what ``make notebooks`` runs).

A kernelspec written into a temporary JUPYTER_PATH points at sys.executable, so a kernelspec
elsewhere (a user's ~/.local/share/jupyter, another python on PATH) cannot run them with other
packages. Each notebook runs in its own folder, so what it writes lands in notebooks/output/
(gitignored); the outputs are saved into the .ipynb, so a code host shows the plots.

    python notebooks/execute.py                    # every notebook in this folder
    python notebooks/execute.py what_if.ipynb      # some of them
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
KERNEL = "edgenav-notebook"
TIMEOUT_S = 1800  # per cell: the paper notebook's default profile run takes minutes


def kernel_dir(root: Path) -> Path:
    """A JUPYTER_PATH under ``root`` whose only kernel runs this interpreter."""
    from ipykernel.kernelspec import get_kernel_dict

    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True, exist_ok=True)
    (spec / "kernel.json").write_text(json.dumps(get_kernel_dict()))  # argv[0]: sys.executable
    return root


def execute(path: Path, cwd: Path, timeout: int = TIMEOUT_S, params: str | None = None):
    """Run ``path`` top to bottom in ``cwd`` (``params`` replaces the cell tagged "parameters");
    returns the executed notebook. Needs JUPYTER_PATH from ``kernel_dir``."""
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    if params is not None:
        tagged = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
        if len(tagged) != 1:
            raise ValueError(f"{path.name}: expected one cell tagged 'parameters'")
        tagged[0].source = params.strip()
    client = NotebookClient(
        nb, kernel_name=KERNEL, timeout=timeout, resources={"metadata": {"path": str(cwd)}}
    )
    client.execute()  # raises CellExecutionError with the cell's traceback on any error
    return nb


def main(names: list[str]) -> int:
    import nbformat

    paths = [HERE / n for n in names] if names else sorted(HERE.glob("*.ipynb"))
    os.environ.setdefault("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["JUPYTER_PATH"] = str(kernel_dir(Path(tmp)))
        for path in paths:
            print(f"executing {path.name}", flush=True)
            nb = execute(path, HERE)
            nb.metadata["kernelspec"] = {"display_name": "Python 3", "language": "python",
                                         "name": "python3"}  # fmt: skip
            nbformat.write(nb, path)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
