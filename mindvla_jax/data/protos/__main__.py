"""``python -m mindvla_jax.data.protos [OUT_ROOT]``: regenerate the committed ``_pb2.py`` modules."""

import sys

from mindvla_jax.data.protos import main

sys.exit(main(sys.argv[1:]))
