# conda env create -f environment.yml && conda activate video2nerf
# The same packages as `pip install -e ".[test]"` (pyproject.toml is the one list of them);
# torch is pinned to the 2.13.0 CPU build. On a CUDA machine, install torch from the
# PyTorch channel or index first and the pin keeps it.
name: video2nerf
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.13.0
      - -e .[test]
