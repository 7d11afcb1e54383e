"""Drawing: the reward figure of each participant's run (figures), the study report's figures
(study_figures) and its self-contained HTML page (report_html).

Each takes the data it draws and returns bytes or a document; nothing here reads SQL or talks
to MLflow, and matplotlib is imported on first use.
"""
