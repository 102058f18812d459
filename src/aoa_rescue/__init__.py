"""aoa-rescue: plan, fly and fuse the DToA angle-of-arrival measurements of drone rescue teams."""

__version__ = "0.1.0"
