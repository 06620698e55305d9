"""The test and bench harness: one place to start a site of odvs processes and to wait on it.

- ``harness.wait``: ``wait_until``, the bounded wait every other wait builds on (standard library
  only, so the processes' own peer waits in ``runtime.session`` use it too);
- ``harness.site``: ``ProcessSite``, world, bridges and agents as processes on this machine (plain
  TCP, mutual TLS with the site ACL, or in network namespaces) with the operator's session;
- ``harness.observe``: ``Observed``, what that session hears, and ``controller_violations``;
- ``harness.netns``: ``Net``, hosts in network namespaces on one switch, with cuts, loss and delay
  (root only), and ``harness.delay_relay``, the user-space relay behind its delay.

Used by ``odvs-sim demo``, the tests and the benchmarks. It starts the processes as programs and
never imports ``agent``, ``tests`` or ``bench``. This file imports nothing, so that importing
``harness.wait`` stays free of Zenoh.
"""
