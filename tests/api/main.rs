//! The service over real HTTP, one test binary: each module starts the real `svdeblur serve`
//! on a loopback port with a fresh data directory (`support::spawn_app`) and talks to it as a
//! ground station, a generic client or an operator would (`ogc`: the absolute links OGC
//! clients follow, behind proxies or not, and the OGC exception types). The `client` modules run
//! `svdeblur client` against it; `readme` runs the README's walkthrough as written; `postgres`
//! runs servers on a PostgreSQL database (several at once on one), `multinode` two API and two
//! worker nodes on one (fair claims, a worker or API node killed, PostgreSQL restarted); `s3`
//! keeps the blobs in an S3-compatible object store (moto's server) shared by two nodes; `page`
//! drives the operator page in headless Chromium; `inputs` serves an execute request's files
//! from a real HTTP server of its own; `heads` writes raw request heads.

mod support;

mod auth;
mod background;
mod callbacks;
mod captures;
mod cleanup;
mod client;
mod client_retry;
mod clients;
mod disk;
mod docker;
mod errors;
mod heads;
mod inputs;
mod jobs;
mod multinode;
mod ogc;
mod openapi;
mod operations;
mod page;
mod postgres;
mod quality;
mod readme;
mod refusals;
mod restart;
mod s3;
mod same_outputs;
mod shares;
mod token_add;
mod token_revoke;
mod uploads;
