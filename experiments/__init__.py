"""experiments: the orchestration above every service: the scenario runner (three processes over loopback
UDP), the virtual-time lab (the real cores with no sockets), summaries, reports, comparisons, the bench drivers
and the root ``uavedge`` command line.

It is the only package that imports every service; it imports the edge lazily, so the UAV image (no CasADi)
can run its commands.
"""
