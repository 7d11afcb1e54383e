"""prefeval: is the preference a participant showed compatible with the task? (docs/design.md)"""

import os

# torch's large CPU arrays (a solve's [T, S, A] ties and policies, 0.3 GB at 10^6 states) on
# transparent huge pages: first touching them takes one page fault per 2 MB, not per 4 KB (the
# 1.18M-state solve of bench/coinworld_scale.py: 20% less time). Only the page size changes,
# never a number; THP_MEM_ALLOC_ENABLE=0 in the environment keeps 4 KB pages.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
