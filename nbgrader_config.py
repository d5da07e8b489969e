"""nbgrader configuration: the repository root is the course directory.

solutions/<assignment>/<assignment>.ipynb is the instructor's source (with solutions and hidden
tests); exercises/<assignment>/ is the learner's release generated from it.
"""

import os

c = get_config()  # noqa: F821 (injected by nbgrader)

c.CourseDirectory.course_id = "rlcourse"
c.CourseDirectory.source_directory = "solutions"
c.CourseDirectory.release_directory = "exercises"
c.CourseDirectory.db_url = "sqlite:///gradebook.db"

# Training checks run a real agent inside one cell; the slowest takes tens of seconds here.
c.Execute.timeout = 120
# Grading stays quiet: training runs show no progress bar (see rlcourse.core.show_progress).
os.environ["RLCOURSE_PROGRESS"] = "0"
