"""The hardware-in-the-loop run: messages on the wire, the nodes, the run assembly, the lockstep and
real-time runners, the transport, the launcher and the recorder (docs/hil.md, docs/interfaces.md)."""
