"""The read model: studies' jobs, batches and results as SQL reads them (queries), the views of a
study built on them: pages, CSV, Parquet, the summary and the report (reports), and the report's
statistics (analysis).

Nothing here writes jobs or talks to MLflow; rows are plain dicts whose keys come from
prefeval.record and the ORM, and the API turns them into its documents.
"""
