"""The test and bench harness: one place to start a site of odvs processes and to wait on it.

- ``harness.site``: ``ProcessSite``, world, bridges and agents as processes on this machine (plain
  TCP, mutual TLS with the site ACL, or in network namespaces) with the operator's session;
- ``harness.observe``: ``Observed``, what that session hears, and ``controller_violations``;
- ``harness.netns``: ``Net``, hosts in network namespaces on one switch, with cuts, loss and delay
  (root only), and ``harness.delay_relay``, the user-space relay behind its delay.
- ``harness.docrun``: runs the commands a Markdown page shows and compares what they print with
  what it shows (``tests/test_docs_run.py``, for docs/tutorial.md).

Used by ``odvs-sim demo``, the tests and the benchmarks. It starts the processes as programs and
never imports ``agent``, ``tests`` or ``bench``. Its waits build on ``runtime.wait.wait_until``,
the bounded wait every process and test of odvs shares.
"""
