"""aoa-rescue: plan, fly and fuse DToA angle-of-arrival measurements of drone teams that find a lost person."""

__version__ = "0.1.0"
