"""Files written so that an interruption never leaves half a file in place of a good one.

The lowest layer: every package that writes a dataset, a checkpoint or a report uses it.
"""

from .atomic import recover_dir, replace_dir, temp_sibling, write_bytes_atomic, write_text_atomic

__all__ = ["recover_dir", "replace_dir", "temp_sibling", "write_bytes_atomic", "write_text_atomic"]
