"""What every odvs process needs at run time, beside the wire contract: how it opens its Zenoh
session (``session``), the scaled clock it measures durations on (``clock``), and the limiter that
keeps a hostile or broken peer from flooding its log (``ratelimit``), and the one bounded wait
everything that waits builds on (``wait``)."""
