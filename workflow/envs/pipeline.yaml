# The software of every rule under `snakemake --use-conda`: the dependencies of
# `pip install .` (pyproject.toml [project].dependencies, one for one; a test keeps the two
# lists equal). The `pipeline` package itself comes from the workflow folder (common.smk puts
# it on PYTHONPATH), so editing the code needs no new environment.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - torch==2.13.0
      - numpy>=1.26
      - pycolmap>=4.0,<5
      - opencv-contrib-python-headless>=4.11
      - snakemake>=9.0,<10
      - imageio>=2.34
      - imageio-ffmpeg>=0.5
      - scikit-image>=0.22
      - scipy>=1.11
      - numba>=0.61
      - matplotlib>=3.8
      - tqdm>=4.66
      - pyyaml>=6
      - jsonschema>=4.20
      - pillow-heif>=0.18
      - trimesh>=4.0
      - viser>=1.0,<2
