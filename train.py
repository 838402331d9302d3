"""`python train.py`: train LF2WB (see docs/training.md; `python train.py --help`)."""

from lf2wb_jax.train import main

if __name__ == "__main__":
    main()
