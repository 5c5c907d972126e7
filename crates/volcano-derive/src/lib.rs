//! `#[stage_params]`: a stage's parameters stated once. On a stage struct, every field marked
//! `#[param(unit = "...", default = EXPR)]` (or `default` for the type's `Default`, or no default for a required
//! parameter) gets its serde default, and the struct gets `const PARAMS: &[ParamInfo]` with the name, unit, the
//! default as TOML (serialized from the same value serde uses, so the two cannot drift) and the field's doc
//! comment. Fields without `#[param]` must be `#[serde(skip)]` (state, caches): they are not parameters.
//!
//! ```ignore
//! #[volcano_core::stage_params]
//! #[derive(Debug, Clone, Serialize, Deserialize)]
//! #[serde(deny_unknown_fields)]
//! pub struct Wcsph {
//!     /// Tait stiffness B.
//!     #[param(unit = "Pa", default = 50_000.0)]
//!     pub stiffness_pa: f32,
//! }
//! ```
//! Put it above the derives, so serde sees the defaults it adds.

use proc_macro::TokenStream;
use quote::{format_ident, quote};
use syn::parse::Parser;
use syn::punctuated::Punctuated;
use syn::{Expr, Fields, ItemStruct, LitStr, Meta, Token, parse_macro_input};

enum Default {
    /// Required: no serde default.
    None,
    /// `Default::default()` of the type.
    Type,
    /// This expression.
    Expr(Box<Expr>),
}

struct Param {
    unit: LitStr,
    default: Default,
}

fn parse_param(attr: &syn::Attribute) -> syn::Result<Param> {
    let metas = Punctuated::<Meta, Token![,]>::parse_terminated.parse2(match &attr.meta {
        Meta::List(l) => l.tokens.clone(),
        other => return Err(syn::Error::new_spanned(other, "expected #[param(unit = \"...\", default = ...)]")),
    })?;
    let mut unit = None;
    let mut default = Default::None;
    for m in metas {
        match m {
            Meta::NameValue(nv) if nv.path.is_ident("unit") => match nv.value {
                Expr::Lit(syn::ExprLit { lit: syn::Lit::Str(s), .. }) => unit = Some(s),
                other => {
                    return Err(syn::Error::new_spanned(other, "unit must be a string (\"\" for names and flags)"));
                }
            },
            Meta::NameValue(nv) if nv.path.is_ident("default") => default = Default::Expr(Box::new(nv.value)),
            Meta::Path(p) if p.is_ident("default") => default = Default::Type,
            other => return Err(syn::Error::new_spanned(other, "unknown key: expected `unit` or `default`")),
        }
    }
    let unit = unit.ok_or_else(|| syn::Error::new_spanned(attr, "#[param] needs a unit (\"\" for names and flags)"))?;
    Ok(Param { unit, default })
}

/// The doc comment of a field, its lines joined by spaces.
fn doc_of(attrs: &[syn::Attribute]) -> String {
    let mut lines = Vec::new();
    for a in attrs {
        if let Meta::NameValue(nv) = &a.meta
            && nv.path.is_ident("doc")
            && let Expr::Lit(syn::ExprLit { lit: syn::Lit::Str(s), .. }) = &nv.value
        {
            lines.push(s.value().trim().to_string());
        }
    }
    lines.join(" ").trim().to_string()
}

fn is_serde_skip(attrs: &[syn::Attribute]) -> bool {
    attrs.iter().any(|a| {
        a.path().is_ident("serde")
            && a.parse_args_with(Punctuated::<Meta, Token![,]>::parse_terminated)
                .is_ok_and(|ms| ms.iter().any(|m| m.path().is_ident("skip")))
    })
}

/// See the crate documentation.
#[proc_macro_attribute]
pub fn stage_params(args: TokenStream, input: TokenStream) -> TokenStream {
    if !args.is_empty() {
        return syn::Error::new(proc_macro2::Span::call_site(), "#[stage_params] takes no arguments")
            .to_compile_error()
            .into();
    }
    let mut item = parse_macro_input!(input as ItemStruct);
    match expand(&mut item) {
        Ok(extra) => quote!(#item #extra).into(),
        Err(e) => e.to_compile_error().into(),
    }
}

fn expand(item: &mut ItemStruct) -> syn::Result<proc_macro2::TokenStream> {
    let ident = item.ident.clone();
    let Fields::Named(fields) = &mut item.fields else {
        return Err(syn::Error::new_spanned(&item.ident, "#[stage_params] needs a struct with named fields"));
    };
    let mut fns = Vec::new();
    let mut infos = Vec::new();
    for f in fields.named.iter_mut() {
        let Some(pos) = f.attrs.iter().position(|a| a.path().is_ident("param")) else {
            if !is_serde_skip(&f.attrs) {
                return Err(syn::Error::new_spanned(
                    f,
                    "a field of a stage is a #[param(unit = ...)] or #[serde(skip)] (state, caches)",
                ));
            }
            continue;
        };
        let attr = f.attrs.remove(pos);
        let param = parse_param(&attr)?;
        let name = f.ident.clone().ok_or_else(|| syn::Error::new_spanned(&*f, "a named field"))?;
        let key = name.to_string();
        let ty = &f.ty;
        let doc = doc_of(&f.attrs);
        if doc.is_empty() {
            return Err(syn::Error::new_spanned(&*f, "a parameter needs a doc comment (it is its documentation)"));
        }
        let unit = &param.unit;
        let default_fn = format_ident!("__{}_default_{}", ident, name);
        let default = match &param.default {
            Default::None => quote!(volcano_core::stage::ParamDefault::Required),
            Default::Type => {
                f.attrs.push(syn::parse_quote!(#[serde(default)]));
                fns.push(quote! {
                    #[allow(non_snake_case)]
                    fn #default_fn() -> String {
                        volcano_core::stage::toml_text(&<#ty as ::core::default::Default>::default())
                    }
                });
                quote!(volcano_core::stage::ParamDefault::Value(#default_fn))
            }
            Default::Expr(e) => {
                let value_fn = format_ident!("__{}_default_value_{}", ident, name);
                let path = LitStr::new(&value_fn.to_string(), proc_macro2::Span::call_site());
                f.attrs.push(syn::parse_quote!(#[serde(default = #path)]));
                fns.push(quote! {
                    #[allow(non_snake_case)]
                    fn #value_fn() -> #ty {
                        #e
                    }
                    #[allow(non_snake_case)]
                    fn #default_fn() -> String {
                        volcano_core::stage::toml_text(&#value_fn())
                    }
                });
                quote!(volcano_core::stage::ParamDefault::Value(#default_fn))
            }
        };
        infos.push(quote! {
            volcano_core::stage::ParamInfo { name: #key, unit: #unit, default: #default, doc: #doc }
        });
    }
    Ok(quote! {
        #(#fns)*
        impl #ident {
            /// The parameters of this stage type (name, unit, default, doc), from their declarations.
            pub const PARAMS: &'static [volcano_core::stage::ParamInfo] = &[#(#infos),*];
        }
    })
}
