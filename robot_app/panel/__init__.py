"""The operator panel (viser): pick a task, learn it, watch the arm and the curves, E-STOP.

    robot-app panel [--host 127.0.0.1] [--port 8080] [--token-file FILE] [--handover-s 10]
                    [--runs-dir DIR]          # or the token in $ROBOT_APP_PANEL_TOKEN

robot_app.panel.session holds the state (one run, the operator log); control.py who controls
(handover) and the per-client video workers; security.py the doors (Origin/Host checks, the
token, client-chosen run names); app.py serves every browser and render.py draws its page
(throttled). The panel never imports a backend: it posts requests to the run object, whose
data workers own the arms.
"""
