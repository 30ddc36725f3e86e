from setuptools import find_packages, setup

setup(
    name="torchspline",
    version="0.1.0",
    description="Continuous-time visual-inertial estimation with cumulative B-splines on Lie groups, in PyTorch",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    python_requires=">=3.11",
    packages=find_packages(include=["torchspline", "torchspline.*"]),
    package_data={"torchspline": ["py.typed", "_native_*.c", "_native_common.h"]},
    install_requires=["torch>=2.5", "kornia>=0.7", "pytorch-kinematics>=0.7", "numpy>=1.24", "pyyaml>=6", "tqdm>=4.60"],
    extras_require={
        "test": ["pytest>=7"],
        "docs": ["sphinx>=7"],
        "plot": ["matplotlib>=3.5"],
        "bench": ["pypose==0.9.5"],
    },
    entry_points={"console_scripts": ["torchspline=torchspline.cli:main"]},
    license="BSD-3-Clause",
)
