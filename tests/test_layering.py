"""Layering: the env-side transforms never import the model side (backbone-agnostic)."""

import subprocess
import sys


def test_transforms_import_nothing_from_modules():
    code = ("import sys, t3vf_rl.transforms, t3vf_rl.tokenizer; "
            "print(sorted(m for m in sys.modules if m.startswith('t3vf_rl.modules')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_old_tokenizer_path_is_the_same_class():
    from t3vf_rl.modules.tokenizer import ByteTokenizer as Old
    from t3vf_rl.tokenizer import ByteTokenizer

    assert Old is ByteTokenizer
