"""The live view: a scope and a command panel for the running daemon, in the browser.

``pneuservo view`` (pneuservo.cli.view) runs pneuservo.view.server in a process of its own.
It reads the telemetry ring read-only (pneuservo.view.feed), decimates it for display,
and sends commands through the daemon's Unix socket after the token check
(pneuservo.view.token) and the same validation as the socket's. The page (static/) plots
with uPlot, vendored, so it works on a rig PC with no internet.
"""
