//! The template-worker service: one instance of one template family. It
//! loads the trained TopoNet, keeps the SPN of its template, answers part
//! batches on `toponet/eval/<template>/<worker>` with the model's pure part
//! evaluation (`toponet_model::template_spn::evaluate_parts`), and announces
//! itself with the liveliness token `toponet/workers/<template>/<worker>`
//! (declared after its queryable, so whoever sees the token can query it).
//! Any number of instances of a family share the work.
//!
//! # Layout
//!
//! - [`Config`]: what a deployment sets (TOML or flags).
//! - [`run`]: the service loop.
//! - [`evaluate`]: a wire batch to wire results (pure).

#![deny(missing_docs)]

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use toponet_model::template::Template;
use toponet_model::template_spn::{self, PartOutputs, TemplateSpn};
use toponet_model::topo::TopoNet;
use toponet_proto::{Name, PartBatch, PartResults, keys};
use toponet_runtime::inbox::Bounds;
use toponet_runtime::wire::read_binary;
use toponet_runtime::{Health, Inbox, RuntimeError, SessionConfig};
use zenoh::bytes::Encoding;

/// The service's name in health keys (suffixed with the template).
pub const SERVICE: &str = "template-worker";

/// Settings of a template worker.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Robot name for the health key (the worker serves any robot).
    pub robot: String,
    /// Zenoh session (used by the binary).
    pub session: SessionConfig,
    /// The template family (`singleton`, `pair`, `three`, `four`, `five`,
    /// `star3`, `star4`).
    pub template: String,
    /// Worker id; default: the session id and a counter.
    pub worker_id: Option<String>,
    /// The trained TopoNet file.
    pub model: PathBuf,
    /// Health report period (ms).
    pub health_interval_ms: u64,
}

toponet_runtime::service_config!(Config);

impl Default for Config {
    fn default() -> Self {
        Config {
            robot: "r1".into(),
            session: SessionConfig::default(),
            template: "pair".into(),
            worker_id: None,
            model: PathBuf::from("toponet.model"),
            health_interval_ms: 1000,
        }
    }
}

/// Why a batch could not be evaluated.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum EvalError {
    /// The batch is for another template or class count, or has wrong sizes.
    #[error("batch does not fit this worker: {0}")]
    Mismatch(String),
    /// The model refused it.
    #[error(transparent)]
    Model(#[from] toponet_model::error::ModelError),
    /// The results are not valid part results (a NaN, say).
    #[error("results would be invalid: {0}")]
    Results(String),
}

/// Evaluates a wire batch with `spn` (pure).
pub fn evaluate(spn: &TemplateSpn, batch: &PartBatch) -> Result<PartResults, EvalError> {
    let t = spn.template();
    if batch.template.as_str() != t.name() || batch.nodes_per_part as usize != t.size() {
        return Err(EvalError::Mismatch(format!(
            "a {} batch of {}-node parts sent to the {t} worker",
            batch.template, batch.nodes_per_part
        )));
    }
    let model_batch = template_spn::PartBatch {
        template: t,
        num_classes: batch.classes,
        log_values: batch.log_values.clone(),
        clamps: batch.clamps.clone(),
        outputs: PartOutputs {
            clamped: batch.want_clamped,
            mpe: batch.want_mpe,
        },
    };
    let r = template_spn::evaluate_parts(spn, &model_batch)?;
    let results = PartResults::new(
        batch.batch,
        batch.classes,
        batch.nodes_per_part,
        r.log_value,
        r.log_clamped,
        r.mpe_log_value,
        r.mpe_assignment,
    );
    // What the aggregator would refuse is an error here, not a reply.
    toponet_proto::Internal::validate(&results).map_err(EvalError::Results)?;
    Ok(results)
}

static INSTANCES: AtomicU64 = AtomicU64::new(0);

/// Runs one template worker on `session` until `shutdown` resolves.
pub async fn run(
    session: zenoh::Session,
    config: Config,
    shutdown: impl Future<Output = ()>,
) -> Result<(), RuntimeError> {
    let robot = toponet_runtime::config_name(config.robot.clone())?;
    let template = Template::from_name(&config.template)
        .ok_or_else(|| RuntimeError::Config(format!("unknown template {:?}", config.template)))?;
    let model = TopoNet::load(&config.model).map_err(|e| {
        RuntimeError::Config(format!("TopoNet model {}: {e}", config.model.display()))
    })?;
    let spn = Arc::new(
        model
            .spn(template)
            .ok_or_else(|| RuntimeError::Config(format!("the model has no {template} SPN")))?
            .clone(),
    );
    let worker = match &config.worker_id {
        Some(w) => w.clone(),
        None => format!(
            "{}-{}",
            session.zid(),
            INSTANCES.fetch_add(1, Ordering::Relaxed)
        ),
    };
    let worker = Name::new(worker).map_err(|e| RuntimeError::Config(e.to_string()))?;
    let family = Name::new(template.name()).expect("template names are key segments");
    let health = Health::new(&format!("{SERVICE}-{template}"), worker.as_str());
    let health_task = toponet_runtime::HealthTask::spawn(
        &session,
        &robot,
        Name::new(format!("{SERVICE}-{template}-{worker}"))
            .unwrap_or_else(|_| Name::new(format!("{SERVICE}-{template}")).expect("name")),
        &health,
        Duration::from_millis(config.health_interval_ms),
    );
    let key = keys::eval(&family, &worker);
    // Batches wait in an inbox, not in Zenoh's blocking channel: a worker
    // busy with one batch behind 256 more (a flood on its key, or many
    // aggregators) would otherwise hold up its session's receive path,
    // which in one process is every service's (`toponet_runtime::inbox`).
    // A batch past the bounds gets its final reply with no answer, and the
    // aggregator sends it again.
    let queryable = Inbox::queryable(
        &session,
        &key,
        Bounds::new(256, 256 << 20),
        &health,
        "batch_queries_dropped",
    )
    .await?;
    let token = session
        .liveliness()
        .declare_token(keys::worker_token(&family, &worker))
        .await
        .map_err(RuntimeError::zenoh)?;
    tracing::info!(%family, %worker, "template worker up");
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            q = queryable.recv() => {
                let batch = match q.payload().map(read_binary::<PartBatch>) {
                    Some(Ok(b)) => b,
                    Some(Err(e)) => {
                        health.reject("batch_decode", &e);
                        let _ = q.reply_err(e.to_string()).await;
                        continue;
                    }
                    None => {
                        health.reject("batch_empty", "query without payload");
                        let _ = q.reply_err("a part batch query needs a payload").await;
                        continue;
                    }
                };
                let parts = batch.len() as u64;
                let s = Arc::clone(&spn);
                let result = tokio::task::spawn_blocking(move || evaluate(&s, &batch)).await;
                match result {
                    Ok(Ok(r)) => {
                        health.incr("batches");
                        health.add("parts", parts);
                        if let Err(e) = q
                            .reply(key.clone(), toponet_proto::encode(&r))
                            .encoding(Encoding::APPLICATION_OCTET_STREAM)
                            .await
                        {
                            tracing::warn!("result reply failed: {e}");
                        }
                    }
                    Ok(Err(e)) => {
                        health.reject("batch_invalid", &e);
                        let _ = q.reply_err(e.to_string()).await;
                    }
                    Err(e) => {
                        health.reject("evaluation_panic", &e);
                        let _ = q.reply_err("evaluation failed").await;
                    }
                }
            }
            () = &mut shutdown => break,
        }
    }
    drop(token);
    health_task.stop().await;
    Ok(())
}
