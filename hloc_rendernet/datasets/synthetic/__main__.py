"""``python -m hloc_rendernet.datasets.synthetic``: the generator's command line (see :mod:`.generate`)."""

from .generate import _cli

if __name__ == "__main__":
    _cli()
