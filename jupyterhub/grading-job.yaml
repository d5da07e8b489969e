# A class graded past one machine: `rlcourse grade` (rlcourse/grader/batch.py) as a Kubernetes
# indexed Job, one pod per partition of the class, every pod against one PostgreSQL gradebook.
# NOT RUN by this repository's tests (no Kubernetes cluster here); tests/test_grading_job.py
# checks every object below against the Kubernetes API's own models (the `kubernetes` client)
# and that each pod's command is one `rlcourse grade` accepts. docs/instructors.md ("A class:
# one machine, and beyond") says how to run it.
#
# Before: the password of the gradebook in a Secret (never in this file),
#   kubectl create secret generic rlcourse-gradebook --from-literal=password="$(openssl rand -hex 16)"
# and the course directory (a clone of this repository, with `nbgrader collect` done: the
# submissions in submitted/) on the ReadWriteMany volume `rlcourse-course` (NFS, CephFS, a cloud
# file share), the same one the instructor's server mounts as ~/rlcourse. The pods write the
# graded notebooks and the feedback there (autograded/, feedback/); the grades go to PostgreSQL.
---
apiVersion: v1
kind: Service
metadata:
  name: rlcourse-gradebook
spec:
  selector:
    app: rlcourse-gradebook
  ports:
    - port: 5432
      targetPort: 5432
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: rlcourse-gradebook
spec:
  serviceName: rlcourse-gradebook
  replicas: 1
  selector:
    matchLabels:
      app: rlcourse-gradebook
  template:
    metadata:
      labels:
        app: rlcourse-gradebook
    spec:
      containers:
        - name: postgres
          image: postgres:17
          env:
            - name: POSTGRES_USER
              value: grader
            - name: POSTGRES_DB
              value: rlcourse
            - name: POSTGRES_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: rlcourse-gradebook
                  key: password
            - name: PGDATA
              value: /var/lib/postgresql/data/pgdata
          ports:
            - containerPort: 5432
          readinessProbe:
            exec:
              command: [pg_isready, -U, grader, -d, rlcourse]
          volumeMounts:
            - name: data
              mountPath: /var/lib/postgresql/data
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 10Gi
---
apiVersion: batch/v1
kind: Job
metadata:
  name: rlcourse-grade-q-learning  # one Job per assignment: set ASSIGNMENT below
spec:
  completionMode: Indexed
  completions: 8  # the number of partitions: PARTS below says the same
  parallelism: 8
  backoffLimitPerIndex: 1  # a partition that fails is retried once, alone
  template:
    spec:
      restartPolicy: Never
      # bubblewrap makes user, PID, mount and network namespaces and mounts its own /proc: the
      # pod runs in a user namespace of its own (Kubernetes >= 1.30 with user namespaces on),
      # with the same security context as the instructors' servers in zero-to-jupyterhub.yaml.
      hostUsers: false
      containers:
        - name: grader
          image: registry.example.org/rlcourse-singleuser:0.1.0  # as zero-to-jupyterhub.yaml
          workingDir: /srv/rlcourse
          command: [sh, -c]
          # JOB_COMPLETION_INDEX (0 to completions - 1) is set by Kubernetes in every pod.
          args:
            - >-
              exec rlcourse grade "$ASSIGNMENT" --partition "$JOB_COMPLETION_INDEX/$PARTS"
              -- "--CourseDirectory.db_url=postgresql+psycopg2://grader:$GRADEBOOK_PASSWORD@rlcourse-gradebook/rlcourse"
          env:
            - name: ASSIGNMENT
              value: q_learning
            - name: PARTS
              value: "8"
            - name: OMP_NUM_THREADS
              value: "1"  # as every server of the class: grades depend on the thread count
            - name: GRADEBOOK_PASSWORD
              valueFrom:
                secretKeyRef:
                  name: rlcourse-gradebook
                  key: password
          securityContext:
            procMount: Unmasked
            seccompProfile:
              type: Unconfined
            appArmorProfile:
              type: Unconfined
            allowPrivilegeEscalation: false
            capabilities:
              drop: [ALL]
          resources:
            # one notebook at a time per pod: one core; the grader's own limit is 8 GiB of
            # address space, a submission's kernel 4 GiB (nbgrader_config.py)
            requests:
              cpu: "1"
              memory: 4Gi
            limits:
              memory: 12Gi
          volumeMounts:
            - name: course
              mountPath: /srv/rlcourse
      volumes:
        - name: course
          persistentVolumeClaim:
            claimName: rlcourse-course
