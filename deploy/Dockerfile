# The bench, built once: `docker build -f deploy/Dockerfile -t amb-hil .` from the checkout.
# The image holds hil, controller and plant-emulator (hil starts the other two from its own
# directory) and the scenario catalog and campaigns; every shard of a campaign runs it.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
# The workspace's one profile (optimised, no debug assertions): the binaries the test
# command and ./hil use.
RUN cargo build --locked --workspace --bins \
 && mkdir -p /out/bin \
 && cp target/debug/hil target/debug/controller target/debug/plant-emulator /out/bin/

FROM debian:bookworm-slim
COPY --from=build /out/bin/ /opt/amb-hil/bin/
COPY scenarios/catalog/ /opt/amb-hil/scenarios/catalog/
COPY scenarios/campaigns/ /opt/amb-hil/scenarios/campaigns/
COPY spindle/nominal.toml /opt/amb-hil/spindle/nominal.toml
COPY controller/controller.toml /opt/amb-hil/controller/controller.toml
ENV PATH=/opt/amb-hil/bin:$PATH
WORKDIR /opt/amb-hil
ENTRYPOINT ["hil"]
CMD ["list"]
