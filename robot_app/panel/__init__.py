"""The operator panel (viser): pick a task, learn it, watch the arm and the curves, E-STOP.

    robot-app panel [--host 127.0.0.1] [--port 8080] [--token T] [--runs-dir DIR]

robot_app.panel.session holds the state (one run, one controlling client, the operator log);
robot_app.panel.app renders it for every browser. The panel never imports a backend: it posts
requests to the run object, whose data workers own the arms.
"""
