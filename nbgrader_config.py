"""nbgrader configuration: the repository root is the course root.

solutions/ is nbgrader's source directory, labs/ its release directory. Runtime
artefacts (gradebook.db, submitted/, autograded/, feedback/) are git-ignored;
`python -m autograder` keeps its own gradebooks out of the tree entirely.
"""
import os

c = get_config()  # noqa: F821 (provided by nbgrader)

c.CourseDirectory.root = os.path.dirname(os.path.abspath(__file__))
c.CourseDirectory.course_id = "offline-rl"
c.CourseDirectory.source_directory = "solutions"
c.CourseDirectory.release_directory = "labs"
# The jupytext sources hold the solutions: never copy them into a release.
c.CourseDirectory.ignore = [".ipynb_checkpoints", "*.pyc", "__pycache__", "feedback", "*.pct.py"]
c.ClearSolutions.code_stub = {"python": "# YOUR CODE HERE\nraise NotImplementedError()"}
