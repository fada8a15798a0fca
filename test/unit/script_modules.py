"""The repository's scripts (scripts/<name>, Python without a .py suffix) as modules, so that
tests can call their functions."""

import importlib.util
import os
from importlib.machinery import SourceFileLoader

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..")


def load_script(name: str):
    """scripts/<name>, imported as the module ``name``."""
    path = os.path.join(ROOT, "scripts", name)
    spec = importlib.util.spec_from_loader(name, SourceFileLoader(name, path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
