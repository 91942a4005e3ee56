# The SageNav image: one `sagenav` binary, each service a different command
# (`sagenav serve simulator|scene-graph|planner|policy`, `sagenav up` for the
# orchestrator). Built by deploy/build-images.sh from a base image made locally with
# debootstrap, and the host-built release binary (same Debian release, so glibc matches).
# A build-in-container variant for machines with a registry is deploy/Dockerfile.build;
# it was not built here (no image can be pulled on this machine).
ARG BASE=sagenav-base:bookworm
FROM ${BASE}

RUN groupadd --system --gid 10001 sagenav \
 && useradd --system --uid 10001 --gid 10001 --home-dir /var/lib/sagenav --create-home --shell /usr/sbin/nologin sagenav \
 && mkdir -p /var/lib/sagenav/db /var/lib/sagenav/models \
 && chown -R sagenav:sagenav /var/lib/sagenav

COPY sagenav /usr/local/bin/sagenav
COPY models /opt/sagenav/models

# No secrets here: an external LLM's key comes from the environment at run time.
ENV SAGENAV_MODELS=/opt/sagenav/models \
    SAGENAV__MODELS__DIR=/var/lib/sagenav/models \
    SAGENAV__STORE__PATH=/var/lib/sagenav/db/sagenav.sqlite \
    SAGENAV__HEALTH__ADDR=127.0.0.1:50051 \
    RUST_LOG=info
WORKDIR /var/lib/sagenav
USER sagenav:sagenav
VOLUME ["/var/lib/sagenav/db", "/var/lib/sagenav/models"]
HEALTHCHECK --interval=5s --timeout=3s --start-period=60s --retries=3 CMD ["sagenav", "health"]
ENTRYPOINT ["sagenav"]
CMD ["--help"]
