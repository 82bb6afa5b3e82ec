#!/usr/bin/env python3
"""`train/export.py CKPT -o PKG`: see tacsushi_train/export.py."""
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from tacsushi_train.export import main  # noqa: E402

sys.exit(main())
