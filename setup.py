"""Build hook only; the project is configured in pyproject.toml.

The trained weights live in the checkout's ``weights/`` (where training writes them and the
defaults name them). A wheel copies them into ``perception_common/bundled_weights/``, where
``perception_common/weights_path.py`` finds them once installed, so `pip install .` works
outside the checkout. Only the released files are copied: safetensors and their JSON.
"""
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

WEIGHT_PATTERNS = ("*.safetensors", "*.json")
BUNDLED = Path("perception_common") / "bundled_weights"


class build_py_with_weights(build_py):
    def run(self) -> None:
        super().run()
        if self.editable_mode:  # an editable install finds the checkout's weights/ directly
            return
        source = Path(__file__).resolve().parent / "weights"
        target = Path(self.build_lib) / BUNDLED
        self.mkpath(str(target))
        for pattern in WEIGHT_PATTERNS:
            for f in sorted(source.glob(pattern)):
                self.copy_file(str(f), str(target / f.name))


setup(cmdclass={"build_py": build_py_with_weights})
